#!/usr/bin/env bash
# The shipped ML45 bundle through the server on every ML45 meta-test task: one demonstration each, 5 episodes, seed
# block 3 (not one the result tables use). results/sim/ holds a run's logs.
# Usage: experiments/one-demo/sim_ml45.sh
cd "$(dirname "$0")/../.." && exec experiments/sim_through_server.sh bundles/metaworld-ml45 metaworld 3 5 \
  bin-picking-v3 box-close-v3 hand-insert-v3 door-lock-v3 door-unlock-v3
