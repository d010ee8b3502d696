#!/usr/bin/env bash
# A scheduler on this node and one `dask cuda worker` (one Dask worker per GPU) on each node given, over ssh.
#   deploy/start-cluster.sh NODE [NODE ...]
# Returns once the scheduler runs and a worker of every node has joined (they keep running); prints the
# scheduler's address and the command that stops them. Ctrl-C (or SIGTERM) before then stops everything it
# started; so does a timeout (START_TIMEOUT).
# Environment:
#   SCHEDULER_FILE   where the scheduler writes its address (default ~/btfdist-scheduler.json; a shared path)
#   BTFDIST_ENV      activate script of the job environment (default ~/btfdist-env/bin/activate)
#   MEMORY_LIMIT     host memory per GPU worker (default 60GiB); DEVICE_MEMORY_LIMIT (default 0.9)
#   TLS_DIR          folder with ca.pem, cert.pem, key.pem (deploy/make-certs.sh): scheduler and workers speak TLS
#   WORKER_COMMAND   default "dask cuda worker" ("dask worker" for CPU nodes)
#   START_TIMEOUT    seconds to wait for the scheduler and for the workers (default 300)
# Then: btfdist compress --config configs/cluster.yaml (or configs/tls.yaml). Stop with deploy/stop-cluster.sh.
set -euo pipefail
[ $# -ge 1 ] || { echo "usage: $0 NODE [NODE ...]" >&2; exit 2; }
here="$(cd "$(dirname "$0")" && pwd)"
file="${SCHEDULER_FILE:-$HOME/btfdist-scheduler.json}"
env_script="${BTFDIST_ENV:-$HOME/btfdist-env/bin/activate}"
worker="${WORKER_COMMAND:-dask cuda worker}"
timeout="${START_TIMEOUT:-300}"
tls_scheduler=() tls_worker=""
if [ -n "${TLS_DIR:-}" ]; then
  tls_scheduler=(--protocol tls --tls-ca-file "$TLS_DIR/ca.pem" --tls-cert "$TLS_DIR/cert.pem" --tls-key "$TLS_DIR/key.pem")
  tls_worker="--tls-ca-file $TLS_DIR/ca.pem --tls-cert $TLS_DIR/cert.pem --tls-key $TLS_DIR/key.pem"
fi
stop_all() { SCHEDULER_FILE="$file" "$here/stop-cluster.sh" "$@" > /dev/null 2>&1 || true; }
fail() {   # its own waits first (background commands ignore Ctrl-C), then what it started
  local why="$1"; shift
  kill $(jobs -p) 2> /dev/null || true
  stop_all "$@"
  echo "error: $why; stopped the scheduler and the workers" >&2
}
# Until this script returns, a signal stops what it started: the scheduler and workers run in sessions of
# their own (a terminal's Ctrl-C reaches only this script and its ssh commands).
trap 'trap - INT TERM; fail "interrupted" "$@"; exit 130' INT
trap 'trap - INT TERM; fail "interrupted (SIGTERM)" "$@"; exit 143' TERM
# shellcheck disable=SC1090
source "$env_script"
rm -f "$file"
setsid nohup dask scheduler --scheduler-file "$file" "${tls_scheduler[@]}" < /dev/null \
  > "${file%.json}-scheduler.log" 2>&1 &
echo $! > "${file%.json}.pids"
for _ in $(seq "$timeout"); do [ -s "$file" ] && break; sleep 1 & wait $!; done
[ -s "$file" ] || { fail "the scheduler wrote no $file within $timeout s (see ${file%.json}-scheduler.log)" "$@"; exit 1; }
limits="--memory-limit ${MEMORY_LIMIT:-60GiB}"
[ "$worker" = "dask cuda worker" ] && limits="$limits --device-memory-limit ${DEVICE_MEMORY_LIMIT:-0.9}"
for node in "$@"; do
  # stdin and outputs away from ssh, so that ssh returns once the worker is started.
  # Only the worker goes to the background (not `source ... && worker`, whose subshell would hold ssh's
  # output open and be the pid recorded), so the pid file names the worker.
  ssh "$node" "source $env_script && { setsid nohup $worker --scheduler-file $file $limits $tls_worker \
      < /dev/null > ${file%.json}-worker-$node.log 2>&1 & echo \$! > ${file%.json}-worker-$node.pid; }" < /dev/null &
  wait $!
done
# Wait (interruptibly: in the background) until a worker of every node has joined.
python - "$file" "$#" "$timeout" "${TLS_DIR:-}" <<'EOF' &
import sys
from distributed import Client
from distributed.security import Security

file, nodes, timeout, tls = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
security = Security(tls_ca_file=f"{tls}/ca.pem", tls_client_cert=f"{tls}/cert.pem", tls_client_key=f"{tls}/key.pem",
                    require_encryption=True) if tls else None
try:
    with Client(scheduler_file=file, security=security, timeout="30s") as client:
        client.wait_for_workers(nodes, timeout=timeout)
        print(f"scheduler: {client.scheduler.address} ({len(client.scheduler_info()['workers'])} workers)")
except (OSError, TimeoutError):   # the script's error line says what to read
    sys.exit(1)
EOF
if ! wait $!; then
  fail "not every node's worker joined within $timeout s (see ${file%.json}-worker-*.log)" "$@"
  exit 1
fi
trap - INT TERM
echo "stop them with: SCHEDULER_FILE=$file $here/stop-cluster.sh $*"
