#!/usr/bin/env bash
# A cluster on this machine: one scheduler and two executors as separate
# processes on 127.0.0.1, a query over the sample fleet sent through
# `sql --cluster`, compared with the same query run in-process. The
# processes are stopped on exit, and every step is bounded in time.
#
#   scripts/local-cluster.sh [path/to/fleetgeom]   (default: target/release/fleetgeom)
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${1:-target/release/fleetgeom}
fleet=datasets/sample
work=$(mktemp -d)
pids=()
stop() {
    for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
    wait 2>/dev/null || true
    rm -rf "$work"
}
trap stop EXIT
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
sched=$(free_port)
"$bin" cluster scheduler --bind "127.0.0.1:$sched" 2>"$work/scheduler.log" &
pids+=($!)
for _ in $(seq 50); do
    (exec 3<>"/dev/tcp/127.0.0.1/$sched") 2>/dev/null && break
    sleep 0.1
done
for n in 1 2; do
    "$bin" cluster executor --scheduler "127.0.0.1:$sched" --bind "127.0.0.1:$(free_port)" --concurrency 1 \
        2>"$work/executor$n.log" &
    pids+=($!)
done

query="SELECT line, date, vehicle, count(*) AS samples, round(max(x) - min(x)) AS metres, round(avg(speed) * 3.6, 1) AS kmh
       FROM fleet GROUP BY line, date, vehicle ORDER BY line, date, vehicle"
# each query is bounded: a stuck cluster fails the script instead of hanging it
timeout 60 "$bin" sql --fleet "$fleet" "$query" >"$work/local.txt"
timeout 60 "$bin" sql --fleet "$fleet" --cluster "df://127.0.0.1:$sched" "$query" >"$work/cluster.txt"
if ! diff "$work/local.txt" "$work/cluster.txt"; then
    echo "local-cluster: the cluster's result differs from the local one" >&2
    exit 1
fi
cat "$work/cluster.txt"
echo "local-cluster: the cluster (1 scheduler, 2 executors) gave the local result"
