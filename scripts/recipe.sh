#!/usr/bin/env bash
# The staged image recipe under its environment knobs: mv-recipe (mv_maniskill/cli/recipe.py, whose
# docstring and --help describe the stages, stages.csv and resuming), each knob set passed as its flag:
#   TASK --task, DEMOS --demos, ENCODER --encoder, PRETRAIN --pretrain-updates, QSEEDS --q-seeds,
#   OFFLINE --offline-updates, SEED_BASE --seed-base, TRAIN_EVAL --train-eval-episodes,
#   EVAL_EPISODES --eval-episodes, EVAL_SEED --eval-seed, SUBSETS --subsets (space-separated),
#   PRETRAINED_FROM --pretrained-from, DEMOS_FROM --demos-from, OUT --out, ARGS_OF --print-args.
# Usage: OUT=runs/recipe_sl_300 bash scripts/recipe.sh     (the same as mv-recipe --out runs/recipe_sl_300)
#        ENCODER=mv_towers DEMOS_FROM=runs/recipe_sl_300 OUT=runs/recipe_sl_300_mv_towers bash scripts/recipe.sh
#        ARGS_OF=1 bash scripts/recipe.sh                  (run q1's mv-train arguments, one a line)
set -euo pipefail
cd "$(dirname "$0")/.."
ARGS=()
for knob in TASK:task DEMOS:demos ENCODER:encoder PRETRAIN:pretrain-updates QSEEDS:q-seeds \
  OFFLINE:offline-updates SEED_BASE:seed-base TRAIN_EVAL:train-eval-episodes EVAL_EPISODES:eval-episodes \
  EVAL_SEED:eval-seed PRETRAINED_FROM:pretrained-from DEMOS_FROM:demos-from OUT:out ARGS_OF:print-args; do
  name=${knob%%:*}
  if [ -n "${!name:-}" ]; then ARGS+=("--${knob#*:}" "${!name}"); fi
done
if [ -n "${SUBSETS:-}" ]; then read -ra subsets <<< "$SUBSETS"; ARGS+=(--subsets "${subsets[@]}"); fi
exec .venv/bin/python -m mv_maniskill.cli.recipe "${ARGS[@]}"
