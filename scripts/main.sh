#!/usr/bin/env bash
# Set everything up (idempotent) and run the main job on a small default.
# Usage: bash scripts/main.sh
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export LP_NUM_THREADS="${LP_NUM_THREADS:-1}"
.venv/bin/mv-demo --out outputs/demo
