#!/usr/bin/env bash
# The fixed small evaluation that the architecture step (issue 10) must reproduce exactly: recorded at commit
# the README in this folder names, before the first move. Rerun after the move and compare with compare.py.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export OMP_NUM_THREADS=1
OUT=${OUT:-docs/baselines/architecture}
.venv/bin/dmil collect metaworld --suite ML10 --out data/ML10-b20 --demos-per-task 20 --fewshot-per-task 10 --workers 1
rm -rf runs/baseline-arch
.venv/bin/dmil train --data data/ML10-b20 --out runs/baseline-arch --steps 300 --checkpoint-every 100 --log-every 25
# the loss curve without the wall-time column (the one field that changes from run to run)
.venv/bin/python -c "import csv, sys; r = csv.DictReader(open('runs/baseline-arch/train_log.csv')); \
w = csv.DictWriter(sys.stdout, [f for f in r.fieldnames if f != 'seconds'], extrasaction='ignore'); \
w.writeheader(); w.writerows(r)" > "$OUT/train_log.csv"
.venv/bin/dmil evaluate runs/baseline-arch --data data/ML10-b20 --out "$OUT/eval.json" --shots 1 --episodes 5 \
  --splits test --workers 1 --max-steps 300
# the server path: one POST /adapt through a real dmil-server, then Zenoh act replies
.venv/bin/python docs/baselines/architecture/server_trace.py data/ML10-b20 "$OUT/server_trace.json"
