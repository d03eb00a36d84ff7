# sylva: one image for the coordinator, the workers and the client, in two runtime variants.
#   docker build -f deploy/Dockerfile -t sylva .                      # CPU (lavapipe), the default
#   docker build -f deploy/Dockerfile --target gpu -t sylva-gpu .     # NVIDIA GPUs through Vulkan
# docs/deploy.md explains the GPU variant and how Kubernetes and Slurm use them.
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release -p sylva && strip target/release/sylva

# What both variants share: the binary and an unprivileged user with a fixed id (10001), which
# the Kubernetes manifests name in their securityContext. /var/lib/sylva/data is made owned by it
# so that a named volume mounted there (compose.yaml) starts writable.
FROM debian:bookworm-slim AS base
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 sylva \
 && useradd --system --uid 10001 --gid sylva --create-home --home-dir /var/lib/sylva sylva \
 && install -d -o sylva -g sylva /var/lib/sylva/data
COPY --from=build /src/target/release/sylva /usr/local/bin/sylva
USER 10001:10001
WORKDIR /var/lib/sylva
# 7400: gRPC (clients, workers); 7401: ops (health, KEDA scaler); 9400/9401: metrics.
EXPOSE 7400 7401 9400 9401
ENTRYPOINT ["/usr/local/bin/sylva"]
# The coordinator needs its tokens in SYLVA_COORDINATOR_TOKENS (or --insecure on a trusted network).
CMD ["coordinator", "--listen", "0.0.0.0:7400", "--data-dir", "/var/lib/sylva/data"]

# GPU variant: `sylva worker --backend wgpu` on NVIDIA GPUs through Vulkan. The image carries the
# Vulkan loader (libvulkan1) but no driver: the NVIDIA Container Toolkit (Docker's --gpus, the
# Kubernetes device plugin, Apptainer's --nv) mounts the host driver's libraries into the
# container, and with the `graphics` capability that includes its Vulkan driver,
# libGLX_nvidia.so.0. The loader finds a driver only through an ICD manifest; depending on its
# version the toolkit may or may not mount the host's, so the image ships its own at
# /usr/share/vulkan/icd.d/nvidia_icd.json, pointing at that library (api_version is only a floor:
# the driver reports its own). VK_DRIVER_FILES makes the loader use that manifest alone, so a
# second copy mounted by the toolkit cannot show the same GPU twice. Without Mesa there is no
# software adapter either: `--backend wgpu` opens the NVIDIA GPUs the container sees, one worker
# loop each, and fails loudly when it sees none.
#   docker run --gpus all sylva-gpu worker --coordinator https://HEAD:7400 --ca ca.pem --backend wgpu
FROM base AS gpu
USER root
RUN apt-get update \
 && apt-get install -y --no-install-recommends libvulkan1 \
 && rm -rf /var/lib/apt/lists/* \
 && mkdir -p /usr/share/vulkan/icd.d \
 && printf '%s\n' '{' \
      '    "file_format_version": "1.0.0",' \
      '    "ICD": {"library_path": "libGLX_nvidia.so.0", "api_version": "1.3.0"}' \
      '}' > /usr/share/vulkan/icd.d/nvidia_icd.json
ENV NVIDIA_DRIVER_CAPABILITIES=graphics,compute,utility \
    VK_DRIVER_FILES=/usr/share/vulkan/icd.d/nvidia_icd.json
USER 10001:10001

# CPU variant (the last stage, so the default target): Mesa's Vulkan drivers let the wgpu backend
# run on lavapipe where no GPU is present; `--backend cpu` needs none of it.
FROM base AS cpu
USER root
RUN apt-get update \
 && apt-get install -y --no-install-recommends mesa-vulkan-drivers \
 && rm -rf /var/lib/apt/lists/*
USER 10001:10001
