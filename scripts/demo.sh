#!/usr/bin/env bash
# The main job: set up, plan the paper's narrow-passage scenario offline (figure + recording), then
# run it end to end — router, world, planner, recorder, leader and five followers as separate
# processes on localhost over Zenoh — writing the run's Rerun recording and a figure to runs/.
# Extra arguments go to `formation run` (e.g. --speed 1 for real time, --viewer, --endpoint E).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/formation plan scenarios/narrow_passage.toml --algorithm astar
echo
.venv/bin/formation run scenarios/narrow_passage.toml --speed 4 --rrd runs/narrow_passage-run.rrd --png runs/narrow_passage-run.png "$@"
