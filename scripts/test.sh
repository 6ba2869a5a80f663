#!/usr/bin/env bash
# Set everything up (idempotent) and run the lint and the default test suite (slow tests excluded),
# printing the 15 slowest tests. --fast: the fast tier for every change (heavy tests excluded too).
# Usage: bash scripts/test.sh [--fast] [extra pytest args]     e.g. bash scripts/test.sh -m slow
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export LP_NUM_THREADS="${LP_NUM_THREADS:-1}"
.venv/bin/ruff check mv_maniskill tests scripts
.venv/bin/ruff format --check mv_maniskill tests scripts
TIER=()
if [ "${1:-}" = "--fast" ]; then
  shift
  TIER=(-m "not slow and not heavy")
fi
.venv/bin/python -m pytest -q --durations=15 "${TIER[@]}" "$@"
