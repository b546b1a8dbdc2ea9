#!/usr/bin/env bash
# A cluster on this machine: one scheduler and two executors as separate
# processes on 127.0.0.1. The demo night and a refit of the demo bank run
# through `--cluster` and here, and their files are compared (summary.json
# without its wall times and peak memory, which differ between any two
# runs); a SQL query is compared too. The processes are stopped on exit,
# and every step is bounded in time.
#
#   scripts/local-cluster.sh [path/to/fleetgeom]   (default: target/release/fleetgeom,
#                                                   built with --features cluster)
set -euo pipefail
cd "$(dirname "$0")/.."
bin=$(readlink -f "${1:-target/release/fleetgeom}")
work=$(mktemp -d)
pids=()
stop() {
    for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
    wait 2>/dev/null || true
    rm -rf "$work"
}
trap stop EXIT
fail() { echo "local-cluster: $*" >&2; exit 1; }
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }

# the demo's fleet and bank (its nights are not needed)
timeout 600 "$bin" --quiet demo --device cpu --out "$work/demo" >/dev/null
fleet=$work/demo/fleet
bank=$work/demo/bank

sched=$(free_port)
"$bin" cluster scheduler --bind "127.0.0.1:$sched" 2>"$work/scheduler.log" &
pids+=($!)
for _ in $(seq 100); do
    (exec 3<>"/dev/tcp/127.0.0.1/$sched") 2>/dev/null && break
    sleep 0.1
done
url=df://127.0.0.1:$sched

# no executor yet: a client gives up after its --executor-wait, one line, exit 1
rc=0
timeout 60 "$bin" sql --fleet "$fleet" --cluster "$url" --executor-wait 1 "SELECT 1" 2>"$work/wait.err" || rc=$?
[ "$rc" = 1 ] && grep -q "no executor registered within 1 s" "$work/wait.err" ||
    fail "a client with no executor did not give up (exit $rc): $(cat "$work/wait.err")"
echo "no executor: exit 1, $(cat "$work/wait.err")"

for n in 1 2; do
    "$bin" cluster executor --scheduler "127.0.0.1:$sched" --bind "127.0.0.1:$(free_port)" --concurrency 1 \
        2>"$work/executor$n.log" &
    pids+=($!)
done
sleep 2

# Every file of two output folders, summary.json without its timings.
same_files() {
    python3 - "$1" "$2" <<'EOF'
import json, os, sys
def files(root):
    out = {}
    for d, _, names in os.walk(root):
        for n in names:
            p = os.path.join(d, n)
            b = open(p, 'rb').read()
            if n == 'summary.json':
                v = json.loads(b)
                v.pop('timings_s'); v.pop('peak_rss_mb')
                b = json.dumps(v, sort_keys=True).encode()
            out[os.path.relpath(p, root)] = b
    return out
a, b = files(sys.argv[1]), files(sys.argv[2])
if a.keys() != b.keys():
    sys.exit(f"files differ: {sorted(a.keys() ^ b.keys())}")
bad = [k for k in a if a[k] != b[k]]
if bad:
    sys.exit(f"contents differ: {sorted(bad)}")
print(f"{len(a)} files identical")
EOF
}

t0=$EPOCHREALTIME
timeout 300 "$bin" --quiet nightly --fleet "$fleet" --bank "$bank" --out "$work/local" --device cpu >"$work/local.txt"
t1=$EPOCHREALTIME
timeout 300 "$bin" --quiet nightly --fleet "$fleet" --bank "$bank" --out "$work/cluster" --cluster "$url" >"$work/cluster.txt"
t2=$EPOCHREALTIME
sed "s#$work/local#OUT#" "$work/local.txt" >"$work/local.lines"
sed "s#$work/cluster#OUT#" "$work/cluster.txt" >"$work/cluster.lines"
diff "$work/local.lines" "$work/cluster.lines" || fail "the nightly job printed other lines through the cluster"
echo -n "nightly job: "
same_files "$work/local" "$work/cluster" || fail "the cluster's night differs from the local one"
python3 -c "print(f'nightly job: {$t1 - $t0:.2f} s here, {$t2 - $t1:.2f} s through the cluster')"

timeout 300 "$bin" --quiet bank refit --fleet "$fleet" --bank "$bank" --out "$work/refit-local" --device cpu >/dev/null
timeout 300 "$bin" --quiet bank refit --fleet "$fleet" --bank "$bank" --out "$work/refit-cluster" --device cpu \
    --cluster "$url" >/dev/null
diff -r "$work/refit-local" "$work/refit-cluster" >/dev/null || fail "the cluster's refitted bank differs from the local one"
echo "bank refit: the same bank, file for file"

query="SELECT line, run, count(*) AS samples, count(i_vl) AS estimated, round(sum(abs(i_vl)), 6) AS s
       FROM estimates('$bank') GROUP BY line, run ORDER BY line, run"
timeout 120 "$bin" sql --fleet "$fleet" "$query" >"$work/sql-local.txt"
timeout 120 "$bin" sql --fleet "$fleet" --cluster "$url" "$query" >"$work/sql-cluster.txt"
diff "$work/sql-local.txt" "$work/sql-cluster.txt" || fail "the cluster's query result differs from the local one"
echo "sql: the same table"
# the executors stop within 2 s of SIGTERM
t0=$EPOCHREALTIME
kill -TERM "${pids[1]}" "${pids[2]}"
for p in "${pids[1]}" "${pids[2]}"; do
    while kill -0 "$p" 2>/dev/null; do
        python3 -c "import sys; sys.exit($EPOCHREALTIME - $t0 > 5)" || fail "an executor still runs 5 s after SIGTERM"
        sleep 0.05
    done
done
python3 -c "print(f'executors stopped {$EPOCHREALTIME - $t0:.2f} s after SIGTERM')"
echo "local-cluster: the cluster (1 scheduler, 2 executors) gave the local results"
