#!/usr/bin/env bash
# A shipped bundle through the server, as a robot would use it: for each task, dmil-sim records one demonstration
# with the scripted expert, posts it to /adapt and runs closed-loop episodes over Zenoh (unpaced). Loopback only.
# Usage: experiments/sim_through_server.sh BUNDLE SIMULATOR SEED EPISODES TASK...   (logs in $OUT, default
#   sim-out/<bundle name>; each task's summary line is its log's last line)
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1
bundle=$1 sim=$2 seed=$3 episodes=$4; shift 4
OUT=${OUT:-sim-out/$(basename "$bundle")}
rm -rf "$OUT"; mkdir -p "$OUT"
head -c 24 /dev/urandom | base64 > "$OUT/token.txt"
.venv/bin/dmil-server --bundle "$bundle" --token-file "$OUT/token.txt" --state-dir "$OUT/state" \
  --port 8031 --zenoh-listen tcp/127.0.0.1:7531 --adapt-threads 1 > "$OUT/server.log" 2>&1 &
server=$!
trap 'kill $server' EXIT
for _ in $(seq 60); do curl -sf http://127.0.0.1:8031/v2/health/ready >/dev/null && break; sleep 1; done
for task in "$@"; do
  .venv/bin/dmil-sim "$sim" --task "$task" --robot-id "robot-${task//,/-}" --episodes "$episodes" --seed "$seed" \
    --unpaced --server http://127.0.0.1:8031 --zenoh tcp/127.0.0.1:7531 --token-file "$OUT/token.txt" \
    --out "$OUT/$task" 2>&1 | tee "$OUT/$task.log"
done
