# A coordinator and two CPU workers on one host:
#   docker compose -f deploy/compose.yaml up --build --scale worker=2
#   sylva submit scene.toml --coordinator http://127.0.0.1:7400 -o out.exr
services:
  coordinator:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: sylva
    command: ["coordinator", "--listen", "0.0.0.0:7400"]
    ports:
      - "7400:7400"
  worker:
    image: sylva
    depends_on: [coordinator]
    # Workers dial out to the coordinator; they need no published ports.
    command: ["worker", "--coordinator", "http://coordinator:7400", "--backend", "auto",
              "--cache-dir", "/var/lib/sylva/blobs"]
    # SIGTERM drains: finish the tasks in flight, then exit.
    stop_signal: SIGTERM
    stop_grace_period: 60s
    deploy:
      replicas: 2
