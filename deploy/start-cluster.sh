#!/usr/bin/env bash
# A scheduler on this node and one `dask cuda worker` (one Dask worker per GPU) on each node given, over ssh.
#   deploy/start-cluster.sh NODE [NODE ...]
# Environment:
#   SCHEDULER_FILE   where the scheduler writes its address (default ~/btfdist-scheduler.json; a shared path)
#   BTFDIST_ENV      activate script of the job environment (default ~/btfdist-env/bin/activate)
#   MEMORY_LIMIT     host memory per GPU worker (default 60GiB); DEVICE_MEMORY_LIMIT (default 0.9)
#   TLS_DIR          folder with ca.pem, cert.pem, key.pem (deploy/make-certs.sh): scheduler and workers speak TLS
#   WORKER_COMMAND   default "dask cuda worker" ("dask worker" for CPU nodes)
# Then: btfdist compress --config configs/cluster.yaml (or configs/tls.yaml). Stop with deploy/stop-cluster.sh.
set -euo pipefail
[ $# -ge 1 ] || { echo "usage: $0 NODE [NODE ...]" >&2; exit 2; }
file="${SCHEDULER_FILE:-$HOME/btfdist-scheduler.json}"
env_script="${BTFDIST_ENV:-$HOME/btfdist-env/bin/activate}"
worker="${WORKER_COMMAND:-dask cuda worker}"
tls_scheduler=() tls_worker=""
if [ -n "${TLS_DIR:-}" ]; then
  tls_scheduler=(--protocol tls --tls-ca-file "$TLS_DIR/ca.pem" --tls-cert "$TLS_DIR/cert.pem" --tls-key "$TLS_DIR/key.pem")
  tls_worker="--tls-ca-file $TLS_DIR/ca.pem --tls-cert $TLS_DIR/cert.pem --tls-key $TLS_DIR/key.pem"
fi
# shellcheck disable=SC1090
source "$env_script"
rm -f "$file"
nohup dask scheduler --scheduler-file "$file" "${tls_scheduler[@]}" > "${file%.json}-scheduler.log" 2>&1 &
echo $! > "${file%.json}.pids"
for _ in $(seq 120); do [ -s "$file" ] && break; sleep 1; done
[ -s "$file" ] || { echo "error: the scheduler wrote no $file (see ${file%.json}-scheduler.log)" >&2; exit 1; }
limits="--memory-limit ${MEMORY_LIMIT:-60GiB}"
[ "$worker" = "dask cuda worker" ] && limits="$limits --device-memory-limit ${DEVICE_MEMORY_LIMIT:-0.9}"
for node in "$@"; do
  ssh "$node" "source $env_script && nohup $worker --scheduler-file $file $limits $tls_worker \
      > ${file%.json}-worker-$node.log 2>&1 & echo \$! > ${file%.json}-worker-$node.pid" &
done
wait
echo "scheduler: $(python -c "import json,sys; print(json.load(open(sys.argv[1]))['address'])" "$file")"
