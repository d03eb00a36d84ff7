# sylva: one image for the coordinator, the workers and the client.
#   docker build -f deploy/Dockerfile -t sylva .
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release -p sylva && strip target/release/sylva

FROM debian:bookworm-slim
# Mesa's Vulkan drivers let the wgpu backend run on lavapipe where no GPU is present.
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates mesa-vulkan-drivers \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --create-home --home-dir /var/lib/sylva sylva
COPY --from=build /src/target/release/sylva /usr/local/bin/sylva
USER sylva
WORKDIR /var/lib/sylva
EXPOSE 7400
ENTRYPOINT ["/usr/local/bin/sylva"]
# The coordinator needs its tokens in SYLVA_COORDINATOR_TOKENS (or --insecure on a trusted network).
CMD ["coordinator", "--listen", "0.0.0.0:7400", "--data-dir", "/var/lib/sylva/data"]
