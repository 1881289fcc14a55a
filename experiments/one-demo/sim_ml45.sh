#!/usr/bin/env bash
# The shipped ML45 bundle through the server, as a robot would use it: dmil-sim metaworld records one
# demonstration with the scripted expert, posts it to /adapt and runs closed-loop episodes over Zenoh, for each
# ML45 meta-test task (5 episodes, seed block 3: not one the result tables use). Loopback only.
# Usage: experiments/one-demo/sim_ml45.sh   (logs in $OUT, default sim-out/ml45; results/sim/ holds a run's)
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
OUT=${OUT:-sim-out/ml45}
rm -rf "$OUT"; mkdir -p "$OUT"
head -c 24 /dev/urandom | base64 > "$OUT/token.txt"
.venv/bin/dmil-server --bundle bundles/metaworld-ml45 --token-file "$OUT/token.txt" --state-dir "$OUT/state" \
  --port 8031 --zenoh-listen tcp/127.0.0.1:7531 --adapt-threads 1 > "$OUT/server.log" 2>&1 &
server=$!
trap 'kill $server' EXIT
for _ in $(seq 60); do curl -sf http://127.0.0.1:8031/v2/health/ready >/dev/null && break; sleep 1; done
for task in bin-picking-v3 box-close-v3 hand-insert-v3 door-lock-v3 door-unlock-v3; do
  .venv/bin/dmil-sim metaworld --task "$task" --robot-id "sawyer-$task" --episodes 5 --seed 3 --unpaced \
    --server http://127.0.0.1:8031 --zenoh tcp/127.0.0.1:7531 --token-file "$OUT/token.txt" \
    --out "$OUT/$task" 2>&1 | tee "$OUT/$task.log"
done
