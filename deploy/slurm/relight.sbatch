#!/usr/bin/env bash
# relight on Slurm: the coordinator on the first node of the allocation, one worker per
# remaining node (srun), output on the shared filesystem.
#   sbatch --nodes=5 deploy/slurm/relight.sbatch scenes/paper/job.toml /shared/relight-out
#SBATCH --job-name=relight
#SBATCH --nodes=3
#SBATCH --ntasks-per-node=1
#SBATCH --exclusive
#SBATCH --time=04:00:00
#SBATCH --output=relight-%j.log
set -euo pipefail

job=${1:?usage: sbatch relight.sbatch JOB.toml OUT_DIR}
out=${2:?usage: sbatch relight.sbatch JOB.toml OUT_DIR}
port=${RELIGHT_PORT:-7878}
bin=${RELIGHT_BIN:-}   # folder of relight and relight-worker; empty: from PATH
mkdir -p "$out"
token="$out/token"
[ -s "$token" ] || (umask 077 && openssl rand -hex 32 > "$token")

mapfile -t nodes < <(scontrol show hostnames "${SLURM_JOB_NODELIST:-localhost}")
head_node=${nodes[0]}
workers=$(( ${#nodes[@]} > 1 ? ${#nodes[@]} - 1 : 1 ))

# The coordinator: --resume makes a requeued job continue from its checkpoint.
srun --nodes=1 --ntasks=1 --nodelist="$head_node" \
  "${bin:+$bin/}relight" serve "$job" --out "$out" --listen "0.0.0.0:$port" \
  --token-file "$token" --resume --quiet &
coordinator=$!

# The workers: every other node (or the head node too when alone), all its cores each.
worker_nodes=("${nodes[@]:1}")
[ ${#worker_nodes[@]} -gt 0 ] || worker_nodes=("$head_node")
srun --nodes="$workers" --ntasks="$workers" --ntasks-per-node=1 --nodelist="$(IFS=,; echo "${worker_nodes[*]}")" \
  "${bin:+$bin/}relight-worker" --coordinator "http://$head_node:$port" --token-file "$token" --connect-timeout 300 &

wait "$coordinator"
echo "relight: frames in $out/frames, radiosity in $out/radiosity.npy"
