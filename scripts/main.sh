#!/usr/bin/env bash
# Set everything up (idempotent), then run the main job on a small default:
#   1. render the three camera views of every task (outputs/demo/views.png) and time a random policy;
#   2. collect 20 demonstration episodes of MVStackLarge-v1 with the scripted demonstrator;
#   3. train QT-Opt with the mv_dropout encoder for a few hundred steps (offline phase, then online);
#   4. evaluate it on every subset of the three cameras (the paper's Table I layout);
#   5. evaluate the shipped agents that learned Stacking I on a few episodes, so there is a working
#      agent to see within minutes: the image agent (mv-recipe from 300 demonstrations: five
#      mv_dropout Q-learning seeds on one pretrained state read-out of the three cameras, acting as one
#      ensemble: 65.7 % with all views over 300 never-used episodes; results/stack_large__mv_dropout__recipe300_ensemble5)
#      on every camera subset, and the privileged-state diagnosis
#      (results/stack_large__state_mlp__offline_cql1, which reads object positions, not images; 87.0 % over 200).
# A second run reuses what the first wrote (collection and training resume).
# Usage: bash scripts/main.sh            (larger: edit STEPS / DEMOS / EVAL_EPISODES below or use the CLIs)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export LP_NUM_THREADS="${LP_NUM_THREADS:-1}"
B=.venv/bin
TASK=MVStackLarge-v1
DEMOS="${DEMOS:-20}"
STEPS="${STEPS:-600}"
EVAL_EPISODES="${EVAL_EPISODES:-4}"
RUN=outputs/main__${TASK}__mv_dropout

$B/mv-demo --out outputs/demo --steps 200
$B/mv-collect --task "$TASK" --out outputs/demos_$TASK --episodes "$DEMOS" --policy demo --no-depth
TRAIN=(--task "$TASK" --encoder mv_dropout --demo-dir "outputs/demos_$TASK" --num-envs 2
       --total-env-steps "$STEPS" --offline-updates 200 --eval-interval "$STEPS" --eval-episodes 4
       --checkpoint-interval 200 --output-dir outputs --run-name "$(basename "$RUN")")
if [ -f "$RUN/checkpoint.pt" ]; then TRAIN+=(--resume "$RUN"); fi
$B/mv-train "${TRAIN[@]}"
$B/mv-eval --run "$RUN" --episodes "$EVAL_EPISODES"
SHIPPED_IMAGE=results/stack_large__mv_dropout__recipe300_ensemble5  # its ensemble.json: the runs _q0 .. _q4
echo "[main] the shipped Stacking I image agent ($SHIPPED_IMAGE, an ensemble of five runs), on every subset of its cameras:"
$B/mv-eval --run "$SHIPPED_IMAGE" --episodes "$EVAL_EPISODES" --seed 4000000 --out outputs/shipped_image_agent
SHIPPED=results/stack_large__state_mlp__offline_cql1
echo "[main] the shipped Stacking I agent ($SHIPPED; privileged state, a diagnosis, not the image agent):"
$B/mv-eval --run "$SHIPPED" --episodes "$EVAL_EPISODES" --cem-samples 64 --seed 4000000 --out outputs/shipped_state_agent
echo "[main] views: outputs/demo/views.png; run: $RUN (learning_curve.png, metrics.csv, eval_subsets.png); shipped agents: outputs/shipped_image_agent, outputs/shipped_state_agent"
