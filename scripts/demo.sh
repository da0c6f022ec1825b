#!/usr/bin/env bash
# The main job: set up, then plan the paper's narrow-passage scenario with A* and RRT*,
# writing figures and Rerun recordings to runs/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/formation plan scenarios/narrow_passage.toml --algorithm astar "$@"
echo
.venv/bin/formation plan scenarios/narrow_passage.toml --algorithm rrtstar "$@"
