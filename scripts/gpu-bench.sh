#!/usr/bin/env bash
# GPU benchmarks of the wgpu backend against the CPU reference, printed as one table:
#   LB MLUPS (128³ D3Q19 step), the beech demo's five species' LB lighting (128³, RGB, sky and
#   sun basis, to tolerance), primary Mrays/s on the beech demo at 896×448, and shaded-tile
#   Mrays/s (primary + shadow rays) with the LB term (32³ lattices) and with the ambient term, and
#   the same shaded tiles submitted 1, 4 and 16 per backend call (the worker's tile batches).
# Targets on one H100: species LB lighting ≤ 1 s in all; ≥ 1000 Mrays/s primary.
#
# Usage: scripts/gpu-bench.sh [all|lb|species|trace|shade|batch] [--no-cpu] [--lb-size N] [--lb-steps S]
#        [--species-lattice N] [--shade-lattice N] [--shade-div D]
# Environment:
#   WGPU_BACKEND         backend to use (default vulkan, which NVIDIA drivers provide)
#   SYLVA_BENCH_ADAPTER  adapter index (default 0; the list is printed first)
#   GPU_BENCH_BIN        a prebuilt gpu_bench binary; skips the build (for machines without the
#                        crates registry: build with `cargo build --release -p sylva-worker
#                        --example gpu_bench` elsewhere and copy target/release/examples/gpu_bench)
# Building needs the crates in the local cargo registry or vendored (`cargo fetch` beforehand on
# a machine without network); the release build takes 2–4 minutes on 16 cores.
set -euo pipefail
cd "$(dirname "$0")/.."

export WGPU_BACKEND="${WGPU_BACKEND:-vulkan}"
start_s=$(date +%s)

if [[ -n "${GPU_BENCH_BIN:-}" ]]; then
  bin="$GPU_BENCH_BIN"
else
  echo "== building gpu_bench (release)"
  cargo build --release --locked -p sylva-worker --example gpu_bench
  bin="${CARGO_TARGET_DIR:-target}/release/examples/gpu_bench"
fi

echo "== machine"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
echo "$(nproc) CPU cores; $(date -u +%Y-%m-%dT%H:%MZ)"

echo "== benchmarks"
"$bin" "${@:-all}"
echo "== done in $(( $(date +%s) - start_s )) s"
