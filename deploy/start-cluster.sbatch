#!/usr/bin/env bash
# One SLURM allocation that runs scheduler, GPU workers and the compression: sbatch deploy/start-cluster.sbatch CONFIG
# (CONFIG: a btfdist config with job.input, job.output; its cluster section is replaced by the scheduler file).
# srun starts the scheduler on the first node, then one `dask cuda worker` per node (one Dask worker per GPU);
# the job step of this script runs the compression and the allocation ends with it.
#SBATCH --job-name=btfdist
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gres=gpu:4
#SBATCH --cpus-per-task=32
#SBATCH --mem=0
#SBATCH --time=04:00:00
#SBATCH --output=btfdist-%j.log
set -euo pipefail
config="${1:?usage: sbatch deploy/start-cluster.sbatch CONFIG}"
source "${BTFDIST_ENV:-$HOME/btfdist-env/bin/activate}"
file="$PWD/btfdist-scheduler-$SLURM_JOB_ID.json"
first="$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)"
srun --nodes=1 --ntasks=1 --nodelist="$first" --overlap dask scheduler --scheduler-file "$file" &
for _ in $(seq 120); do [ -s "$file" ] && break; sleep 1; done
srun --ntasks-per-node=1 --overlap dask cuda worker --scheduler-file "$file" \
     --memory-limit "${MEMORY_LIMIT:-60GiB}" --device-memory-limit "${DEVICE_MEMORY_LIMIT:-0.9}" &
python -c "import sys; from distributed import Client; Client(scheduler_file=sys.argv[1], timeout='120s').wait_for_workers(int(sys.argv[2]), timeout=600)" "$file" "$SLURM_JOB_NUM_NODES"
BTFDIST_CLUSTER__SCHEDULER_FILE="$file" btfdist compress --config "$config"
