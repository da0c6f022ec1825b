#!/usr/bin/env bash
# Create .venv (if missing) and install the project with its test tools. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
stamp=.venv/.installed-$(sha1sum pyproject.toml | cut -c1-12)
if [ ! -f "$stamp" ]; then
  echo "setup: installing the project and its test tools into .venv (first run takes a minute or two)"
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet -e ".[test]"
  rm -f .venv/.installed-* && touch "$stamp"
fi
# the compiled planning kernels: loaded from numba's cache in a second, compiled the first time
# (about a minute on 2 cores) after an install or an edit of formation/kernels. With
# FORMATION_WARMUP=later the caller does it (scripts/test.sh: beside the linters, on the other core).
if [ "${FORMATION_WARMUP:-now}" != later ]; then
  start=$SECONDS
  .venv/bin/python -m formation.warmup
  echo "setup: kernels ready in $((SECONDS - start)) s"
fi
