#!/usr/bin/env bash
# The whole test suite: set up, then lint, format check, type check and tests.
set -euo pipefail
cd "$(dirname "$0")/.."
FORMATION_WARMUP=later bash scripts/setup.sh
# the kernels compile (a minute, the first time) while the linters run
log=$(mktemp)
start=$SECONDS
.venv/bin/python -m formation.warmup >"$log" 2>&1 &
warm=$!
trap 'kill $warm 2>/dev/null || true; rm -f "$log"' EXIT
echo "== ruff check";  .venv/bin/ruff check .
echo "== ruff format"; .venv/bin/ruff format --check .
echo "== mypy";        .venv/bin/mypy
if ! wait $warm; then cat "$log" >&2; echo "test: compiling the planning kernels failed" >&2; exit 1; fi
cat "$log"; echo "setup: kernels ready in $((SECONDS - start)) s (beside the linters)"
echo "== pytest";      .venv/bin/python -m pytest -q "$@"
