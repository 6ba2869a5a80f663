#!/usr/bin/env bash
# Set everything up (idempotent) and run the lint and the default test suite (slow tests excluded).
# Usage: bash scripts/test.sh [extra pytest args]     e.g. bash scripts/test.sh -m slow
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export LP_NUM_THREADS="${LP_NUM_THREADS:-1}"
.venv/bin/ruff check mv_maniskill tests scripts
.venv/bin/ruff format --check mv_maniskill tests scripts
.venv/bin/python -m pytest -q "$@"
