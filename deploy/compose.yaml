# A coordinator and two CPU workers on one host. Put the tokens in deploy/.env first:
#   SYLVA_COORDINATOR_TOKENS=submit:me:<token>,worker:nodes:<worker token>
#   SYLVA_WORKER_TOKEN=<worker token>
# (tokens of at least 16 characters, e.g. `openssl rand -hex 16`), then:
#   docker compose -f deploy/compose.yaml up --build --scale worker=2
#   SYLVA_TOKEN=<token> sylva submit scene.toml --coordinator http://127.0.0.1:7400 -o out.exr
services:
  coordinator:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: sylva
    # Blobs, scratch frames and outputs on a volume (room for the blob store's and the frames'
    # caps: 8 + 64 GiB by default).
    command: ["coordinator", "--listen", "0.0.0.0:7400", "--data-dir", "/var/lib/sylva/data"]
    volumes:
      - coordinator-data:/var/lib/sylva/data
    environment:
      SYLVA_COORDINATOR_TOKENS: ${SYLVA_COORDINATOR_TOKENS:?set the coordinator's tokens in deploy/.env}
    ports:
      - "7400:7400"
  worker:
    image: sylva
    depends_on: [coordinator]
    # Workers dial out to the coordinator; they need no published ports.
    command: ["worker", "--coordinator", "http://coordinator:7400", "--backend", "auto",
              "--cache-dir", "/var/lib/sylva/blobs"]
    environment:
      SYLVA_TOKEN: ${SYLVA_WORKER_TOKEN:?set the workers' token in deploy/.env}
    # SIGTERM drains: finish the tasks in flight, then exit.
    stop_signal: SIGTERM
    stop_grace_period: 60s
    deploy:
      replicas: 2
volumes:
  coordinator-data:
