#!/usr/bin/env bash
# Keep what is worth keeping of an mv-recipe job under results/: every Q-learning seed through
# scripts/export_run.py (slim checkpoint, config, metrics, curve, command) as PREFIX_q0 .. PREFIX_q{N-1},
# and PREFIX_ensemble{N}: the ensemble's evaluation cells, the job's stages.csv, its command and an
# ensemble.json over the exported seeds (so mv-eval --run / mv-drift / mv-table read it as one agent),
# with the weights the seeds share stored once there (scripts/export_run.py --share).
# Usage: bash scripts/export_recipe.sh OUT PREFIX "the mv-recipe (or scripts/recipe.sh) command line"
#   e.g. bash scripts/export_recipe.sh runs/recipe_sl_300_mv_towers results/stack_large__mv_towers__recipe300 \
#          "mv-recipe --encoder mv_towers --subsets all --demos-from runs/recipe_sl_300 --out runs/recipe_sl_300_mv_towers"
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=$1 PREFIX=$2 COMMAND=$3
seeds=()
for run in "$OUT"/q[0-9]*/; do
  run=${run%/}
  [ -f "$run/checkpoint.pt" ] || continue
  s=${run##*/q}
  .venv/bin/python scripts/export_run.py "$run" "${PREFIX}_q$s" \
    --command "$COMMAND; this run is its q$s (see $OUT/q$s.log)"
  seeds+=("${PREFIX}_q$s")
done
ens="${PREFIX}_ensemble${#seeds[@]}"
mkdir -p "$ens"
for f in "$OUT"/eval_ensemble/eval_subsets.csv "$OUT"/eval_ensemble/eval_subsets.png "$OUT"/stages.csv; do
  if [ -f "$f" ]; then cp "$f" "$ens/"; fi
done
.venv/bin/python - "$ens" "${seeds[@]}" <<'EOF'
import sys
from pathlib import Path

from mv_maniskill.agents.run import write_ensemble

write_ensemble(Path(sys.argv[1]), [Path(p) for p in sys.argv[2:]])
EOF
# the frozen towers and read-out every seed holds the same, once, in the ensemble's folder
if [ "${#seeds[@]}" -ge 2 ]; then
  .venv/bin/python scripts/export_run.py --share "$ens" || echo "(each seed kept whole)"
fi
printf '%s\n' "$COMMAND" "members: ${seeds[*]}; evaluation cells (eval_subsets.csv) measured on the run folders in $OUT" \
  > "$ens/command.txt"
echo "exported ${#seeds[@]} seeds and $ens"
