#!/usr/bin/env bash
# A task from images as one timed job (Stacking I by default): the recipe of
# results/stack_large__*__recipe300_*, from demonstrations to an ensemble of Q-learning
# seeds, with the wall time of every stage in $OUT/stages.csv.
#   1. record DEMOS demonstrations (images, and the same episodes as state labels for pretraining);
#   2. pretrain the mv_dropout towers and their state read-out on them (PRETRAIN steps), then Q-learn
#      seed 0 on the frozen read-out (offline, cached estimates);
#   3. Q-learn seeds 1 .. QSEEDS-1 on the same frozen read-out, two at a time;
#   4. evaluate the seeds as one ensemble (mv-eval --ensemble) on EVAL_EPISODES greedy episodes from
#      EVAL_SEED with all three views (SUBSETS=all: every camera subset).
# Stages 1-3 are the training job (the "training" row of stages.csv sums them); a killed job rerun with
# the same settings skips the stages it finished and resumes a run from its checkpoint (a pretraining
# from its last report, every 2,000 steps). PRETRAINED_FROM=RUN skips stage 2's pretraining:
# every seed, 0 included, Q-learns on that run's frozen read-out (another Q-phase on one estimator).
# ENCODER picks the image encoder (mv_dropout by default; the single-view encoders get twice the
# pretraining and Q-learning updates, as in the paper, unless PRETRAIN/OFFLINE are given), DEMOS_FROM=DIR
# takes DIR's demonstrations instead of recording new ones (the same episodes for every encoder; their
# recording time is counted as this job's collect stage; for sv_rgbd, which reads depth, the image
# episodes are recorded again with depth, the same seeds, and that time is its collect stage).
# Usage: bash scripts/recipe.sh            (TASK=MVStackLarge-v1 DEMOS=300 PRETRAIN=16000 QSEEDS=5 by default)
#        ENCODER=mv_towers DEMOS_FROM=runs/recipe_sl_300 OUT=runs/recipe_sl_300_mv_towers bash scripts/recipe.sh
#        TASK=MVInsertion-v1 OUT=runs/recipe_ins_300 bash scripts/recipe.sh
#        DEMOS=2000 OUT=runs/recipe_sl_2000 bash scripts/recipe.sh
#        OFFLINE=2500 PRETRAINED_FROM=runs/recipe_sl_300/q0 OUT=runs/recipe_sl_300_u2500 bash scripts/recipe.sh
#        SEED_BASE=5 ENCODER=mv_towers DEMOS_FROM=runs/recipe_sl_300 OUT=runs/recipe_sl_300_mv_towers_s5 bash scripts/recipe.sh
# SEED_BASE=N (0 by default) makes another training seed of the same recipe: run qK gets --seed N+K,
# so the pretraining (q0's) and every Q-learning seed start from other initial weights and batches.
# Every run is mv-train --recipe stack-large-image (mv_maniskill/recipes.py) with the flags that vary
# here; ARGS_OF=K prints run qK's mv-train arguments, one a line, and exits without running anything.
set -euo pipefail
cd "$(dirname "$0")/.."
B=.venv/bin
DEMOS="${DEMOS:-300}"
ENCODER="${ENCODER:-mv_dropout}"
case "$ENCODER" in
  sv_*) UPDATES=2 ;;  # the paper gives its single-view models twice the updates
  *) UPDATES=1 ;;
esac
PRETRAIN="${PRETRAIN:-$((16000 * UPDATES))}"
QSEEDS="${QSEEDS:-5}"
SEED_BASE="${SEED_BASE:-0}"
OFFLINE="${OFFLINE:-$((5000 * UPDATES))}"
ENCODER_ARGS=()  # how the encoder's settings differ from the recipe's (mv_dropout's)
case "$ENCODER" in
  mv_dropout) ;;
  mv_qagg) ENCODER_ARGS=(--dropout-all-views None --readout-head per_view) ;;  # one read-out and one Q-network per view
  *) ENCODER_ARGS=(--dropout-all-views None) ;;  # the share of samples keeping all views is mv_dropout's alone
esac
TRAIN_EVAL="${TRAIN_EVAL:-20}"  # greedy episodes of each Q-learning run's own evaluations
EVAL_SEED="${EVAL_SEED:-11000000}"
EVAL_EPISODES="${EVAL_EPISODES:-100}"
DEFAULT_SUBSETS=shoulder+left+right
case "$ENCODER" in sv_*) DEFAULT_SUBSETS=shoulder ;; esac
SUBSETS="${SUBSETS:-$DEFAULT_SUBSETS}"
PRETRAINED_FROM="${PRETRAINED_FROM:-}"
TASK="${TASK:-MVStackLarge-v1}"
OUT="${OUT:-runs/recipe_${TASK}_${DEMOS}}"
DEMOS_FROM="${DEMOS_FROM:-}"
DEMO_SOURCE="${DEMOS_FROM:-$OUT}"
DEMO_IMAGES="$DEMO_SOURCE/demos_rgb"
# sv_rgbd reads depth: its image demonstrations (the same seeds, so the same episodes) are recorded here
if [ "$ENCODER" = sv_rgbd ]; then DEMO_IMAGES="$OUT/demos_rgbd"; fi

stage() {  # stage NAME COMMAND...: run COMMAND once, record its wall time
  local name=$1 t0
  shift
  if [ -f "$OUT/.done_$name" ]; then echo "[recipe] $name: done before, skipped"; return; fi
  echo "[recipe] $name: $(date -u +%H:%M:%S)"
  t0=$(date +%s)
  "$@"
  echo "$name,$(($(date +%s) - t0))" >> "$OUT/stages.csv"
  touch "$OUT/.done_$name"
}

qlearn_args() {  # qlearn_args SEED: ARGS becomes the mv-train arguments of run qSEED
  local seed=$1 start
  if [ "$seed" -eq 0 ] && [ -z "$PRETRAINED_FROM" ]; then  # q0 pretrains the read-out the others start from
    start=(--pretrain-state-dir "$DEMO_SOURCE/demos_state" --pretrain-updates "$PRETRAIN")
  else
    start=(--pretrained-from "${PRETRAINED_FROM:-$OUT/q0}")
  fi
  ARGS=(--recipe stack-large-image --task "$TASK" --encoder "$ENCODER" "${ENCODER_ARGS[@]}"
    --demo-dir "$DEMO_IMAGES" "${start[@]}" --offline-updates "$OFFLINE" --eval-episodes "$TRAIN_EVAL"
    --no-progress --seed "$((SEED_BASE + seed))" --output-dir "$OUT" --run-name "q$seed")
}

qlearn() {  # qlearn SEED: one Q-learning run, resumed from its checkpoint if it has one
  local seed=$1 run="$OUT/q$1" args
  qlearn_args "$seed"
  args=("${ARGS[@]}")
  if [ -f "$run/checkpoint.pt" ]; then args+=(--resume "$run"); fi
  $B/mv-train "${args[@]}" > "$OUT/q$seed.log" 2>&1
}

collect() {
  if [ "$ENCODER" = sv_rgbd ]; then
    $B/mv-collect --task "$TASK" --out "$DEMO_IMAGES" --episodes "$DEMOS" --cameras shoulder --no-progress
    if [ -n "$DEMOS_FROM" ]; then return; fi  # the state labels are DEMOS_FROM's
    $B/mv-collect --task "$TASK" --out "$OUT/demos_state" --episodes "$DEMOS" --state --no-progress
    return
  fi
  if [ -n "$DEMOS_FROM" ]; then
    echo "[recipe] demonstrations: $DEMOS_FROM (recorded in its collect stage)"
    awk -F, '$1 == "collect" {print $2}' "$DEMOS_FROM/stages.csv" > "$OUT/.collect_seconds"
    return
  fi
  $B/mv-collect --task "$TASK" --out "$OUT/demos_rgb" --episodes "$DEMOS" --no-depth --no-progress
  $B/mv-collect --task "$TASK" --out "$OUT/demos_state" --episodes "$DEMOS" --state --no-progress
}

pretrain_q0() { qlearn 0; }

more_seeds() {
  local s pids=()
  for ((s = 1; s < QSEEDS; s++)); do
    qlearn "$s" &
    pids+=($!)
    if [ ${#pids[@]} -eq 2 ]; then wait "${pids[@]}"; pids=(); fi
  done
  if [ ${#pids[@]} -gt 0 ]; then wait "${pids[@]}"; fi
}

evaluate() {
  local members=() s sub=()
  for ((s = 1; s < QSEEDS; s++)); do members+=("$OUT/q$s"); done
  if [ "$SUBSETS" != all ]; then sub=(--subsets "$SUBSETS"); fi
  $B/mv-eval --run "$OUT/q0" --ensemble "${members[@]}" --episodes "$EVAL_EPISODES" --seed "$EVAL_SEED" \
    "${sub[@]}" --out "$OUT/eval_ensemble" --no-progress
}

if [ -n "${ARGS_OF:-}" ]; then qlearn_args "$ARGS_OF"; printf '%s\n' "${ARGS[@]}"; exit 0; fi
mkdir -p "$OUT"
[ -f "$OUT/stages.csv" ] || echo "stage,seconds" > "$OUT/stages.csv"
stage collect collect
if [ -f "$OUT/.collect_seconds" ]; then  # reused demonstrations: count the time they took to record
  sed -i "s/^collect,.*/collect,$(cat "$OUT/.collect_seconds")/" "$OUT/stages.csv"
  rm "$OUT/.collect_seconds"
fi
stage pretrain_q0 pretrain_q0
stage more_seeds more_seeds
if ! grep -q '^training,' "$OUT/stages.csv"; then
  awk -F, '$1 ~ /^(collect|pretrain_q0|more_seeds)$/ {s += $2} END {print "training," s}' "$OUT/stages.csv" >> "$OUT/stages.csv"
fi
stage "evaluate_${EVAL_SEED}_${SUBSETS}" evaluate
cat "$OUT/stages.csv"
