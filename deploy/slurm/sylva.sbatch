#!/usr/bin/env bash
# sylva on Slurm: a farm that lives for one batch job. The coordinator runs on the job's first
# node, one `sylva worker` per node on every node (each opens every GPU the node gives the job:
# one worker loop per adapter), the scene given as argument is submitted with `sylva submit`, and
# workers and coordinator are stopped when it ends. docs/deploy.md ("Slurm") explains it.
#   sbatch deploy/slurm/sylva.sbatch scene.toml [OUTPUT...]   # default: sylva-JOBID.exr and .png
# Settings from the environment (sbatch passes it on): SYLVA (the command; default `sylva` on
# PATH, e.g. SYLVA="apptainer exec --nv sylva-gpu.sif sylva"), SYLVA_BACKEND (wgpu; cpu for
# nodes without GPUs), SYLVA_PORT, SYLVA_JOB_DIR (tokens and logs, on a file system every node
# sees), SYLVA_NODE_TMP (node-local scratch), SYLVA_DATA_DIR (the coordinator's data folder),
# SYLVA_TLS_CERT, SYLVA_TLS_KEY and SYLVA_CA (TLS, with a certificate for the first node's name).
#SBATCH --job-name=sylva
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=16
#SBATCH --time=02:00:00
#SBATCH --output=sylva-%j.out
# SIGTERM to this script two minutes before the time limit, so that it can stop the farm.
#SBATCH --signal=B:TERM@120
set -euo pipefail

scene=${1:?usage: sbatch sylva.sbatch SCENE.toml [OUTPUT...]}
shift
outputs=("$@")
if [ ${#outputs[@]} -eq 0 ]; then
  outputs=("sylva-$SLURM_JOB_ID.exr" "sylva-$SLURM_JOB_ID.png")
fi
output_flags=()
for output in "${outputs[@]}"; do output_flags+=(-o "$output"); done

read -r -a sylva <<<"${SYLVA:-sylva}"
backend=${SYLVA_BACKEND:-wgpu}
# A port of this job's own, so that two farms sharing a node do not collide.
port=${SYLVA_PORT:-$((20000 + SLURM_JOB_ID % 20000))}
job_dir=${SYLVA_JOB_DIR:-$SLURM_SUBMIT_DIR/sylva-$SLURM_JOB_ID}
node_tmp=${SYLVA_NODE_TMP:-/tmp}/sylva-$SLURM_JOB_ID
data_dir=${SYLVA_DATA_DIR:-$node_tmp/coordinator}
head_node=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | sed -n 1p)

url=http://$head_node:$port
coordinator_tls=()
client_tls=()
if [ -n "${SYLVA_TLS_CERT:-}" ]; then
  coordinator_tls=(--tls-cert "$SYLVA_TLS_CERT" --tls-key "${SYLVA_TLS_KEY:?SYLVA_TLS_KEY goes with SYLVA_TLS_CERT}")
  client_tls=(--ca "${SYLVA_CA:?SYLVA_CA (the CA of SYLVA_TLS_CERT) goes with SYLVA_TLS_CERT}")
  url=https://$head_node:$port
fi

# Tokens for this job only: one for the workers, one for this script's `sylva submit`.
old_umask=$(umask)
umask 077
mkdir -p "$job_dir"
new_token() { head -c 16 /dev/urandom | od -An -tx1 | tr -d ' \n'; }
worker_token=$(new_token)
submit_token=$(new_token)
printf '%s\n' "$worker_token" >"$job_dir/worker.token"
printf '%s\n' "$submit_token" >"$job_dir/submit.token"
cat >"$job_dir/tokens.toml" <<EOF
[[tokens]]
name = "slurm-job-$SLURM_JOB_ID"
role = "submit"
token = "$submit_token"

[[tokens]]
name = "slurm-nodes"
role = "worker"
token = "$worker_token"
EOF
umask "$old_umask"

# SIGTERM, then SIGKILL after GRACE seconds; returns once the process is gone.
# shellcheck disable=SC2317  # (stop and teardown run from the trap)
stop() {
  local pid=$1 grace=$2
  if [ -z "$pid" ] || ! kill -0 "$pid" 2>/dev/null; then return 0; fi
  kill -TERM "$pid" 2>/dev/null || true
  for _ in $(seq "$grace"); do
    kill -0 "$pid" 2>/dev/null || break
    sleep 1
  done
  kill -KILL "$pid" 2>/dev/null || true
  wait "$pid" 2>/dev/null || true
}
coordinator_pid=''
workers_pid=''
submit_pid=''
# Workers first (they drain: finish what they hold), then the coordinator; then the node-local
# scratch. Runs on every exit, including the time limit's SIGTERM.
# shellcheck disable=SC2317
teardown() {
  trap - EXIT TERM INT
  stop "$submit_pid" 10
  stop "$workers_pid" 90
  stop "$coordinator_pid" 30
  srun --ntasks-per-node=1 rm -rf "$node_tmp" || true
}
trap teardown EXIT
trap 'exit 143' TERM INT

# The coordinator runs in this script, on the first node, beside that node's worker.
"${sylva[@]}" coordinator --listen "0.0.0.0:$port" --tokens "$job_dir/tokens.toml" \
  --data-dir "$data_dir" "${coordinator_tls[@]}" >"$job_dir/coordinator.log" 2>&1 &
coordinator_pid=$!

# It listens only once its data folder is open; wait for the port (at most 5 minutes).
listening=no
for _ in $(seq 300); do
  if ! kill -0 "$coordinator_pid" 2>/dev/null; then
    echo "sylva: the coordinator exited; see $job_dir/coordinator.log" >&2
    exit 1
  fi
  if (exec 3<>"/dev/tcp/$head_node/$port") 2>/dev/null; then
    listening=yes
    break
  fi
  sleep 1
done
if [ "$listening" != yes ]; then
  echo "sylva: the coordinator is not listening on $head_node:$port; see $job_dir/coordinator.log" >&2
  exit 1
fi
echo "sylva: coordinator on $url (data in $data_dir on $head_node; tokens and logs in $job_dir)"

# One worker process per node; it opens every adapter it sees (one worker loop each). srun does
# not inherit --cpus-per-task from sbatch (Slurm 22.05 and later), hence the flag.
srun --ntasks-per-node=1 --cpus-per-task="${SLURM_CPUS_PER_TASK:-1}" \
  "${sylva[@]}" worker --coordinator "$url" --backend "$backend" \
  --token-file "$job_dir/worker.token" --cache-dir "$node_tmp/blobs" "${client_tls[@]}" \
  >"$job_dir/workers.log" 2>&1 &
workers_pid=$!

# In the background, so that the time limit's SIGTERM reaches the trap at once; fails early if
# every worker or the coordinator is gone (the log says why).
"${sylva[@]}" submit "$scene" --coordinator "$url" --token-file "$job_dir/submit.token" \
  "${client_tls[@]}" "${output_flags[@]}" &
submit_pid=$!
while kill -0 "$submit_pid" 2>/dev/null; do
  for part in workers coordinator; do
    pid_var=${part}_pid
    if ! kill -0 "${!pid_var}" 2>/dev/null; then
      echo "sylva: the $part exited; see $job_dir/$part.log" >&2
      exit 1
    fi
  done
  sleep 5 &
  wait $! || true
done
status=0
wait "$submit_pid" || status=$?
submit_pid=''
if [ "$status" -eq 0 ]; then
  echo "sylva: wrote ${outputs[*]}"
else
  echo "sylva: sylva submit failed ($status); logs in $job_dir" >&2
fi
exit "$status"
