#!/usr/bin/env bash
# Stop what deploy/start-cluster.sh started (same SCHEDULER_FILE): the workers on each NODE, then the scheduler.
#   deploy/stop-cluster.sh NODE [NODE ...]
set -uo pipefail
file="${SCHEDULER_FILE:-$HOME/btfdist-scheduler.json}"
for node in "$@"; do
  ssh "$node" "kill \$(cat ${file%.json}-worker-$node.pid) 2>/dev/null; rm -f ${file%.json}-worker-$node.pid"
done
kill "$(cat "${file%.json}.pids")" 2>/dev/null
rm -f "${file%.json}.pids" "$file"
