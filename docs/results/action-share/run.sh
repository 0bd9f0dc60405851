#!/bin/bash
# The ahead-first model (docs/results/ahead-first) passes issue 30's part 1 but scores
# GoToRedBallGrey zero-shot 0.053 below v5 (t -2.2, 200 paired episodes); every stage so far
# whose corpus is generate-heavy (action share 0.3, v5's 0.6) scored 0.46-0.48 there.
# Hypothesis: the regression is the action share. The ahead-first stage exactly (same init,
# corpus seed, steps, lr, --decision-weight 1, minigrid_reasoning ahead_first) with the
# action/generate shares given by VARIANT:
#   a55: action 0.55, generate 0.30      a45: action 0.45, generate 0.40
#   a38: action 0.38, generate 0.47 (between ahead-first's 0.30 and a45)
#   a45fl: a45 with every FrozenLake source's weight doubled (a45 lost 0.070 on FrozenLake's
#          generate - score gap, the only check it failed: more FrozenLake answers to learn from)
# then zero-shot against v5 on the same 200 episodes per env (bench/tokenizer.py: "new" is
# the bundled v5, "old" this model) and part 1's 100 paired episodes per env
# (bench/answers.py). From the repository root:
#   bash docs/results/action-share/run.sh a55
set -e
V=${1:?variant: a55 or a45}
D=docs/results/action-share/$V
mkdir -p $D
case $V in
  a55) W='"action": 0.55, "generate": 0.30, "caption": 0.03, "spatial": 0.04, "closer": 0.05, "compare": 0.0, "trap": 0.03' ;;
  a45|a45fl) W='"action": 0.45, "generate": 0.40, "caption": 0.03, "spatial": 0.04, "closer": 0.05, "compare": 0.0, "trap": 0.03' ;;
  a38) W='"action": 0.38, "generate": 0.47, "caption": 0.03, "spatial": 0.04, "closer": 0.05, "compare": 0.0, "trap": 0.03' ;;
  *) echo "unknown variant $V" >&2; exit 2 ;;
esac
S=''
if [ $V = a45fl ]; then
  S=', "source_weights": {"frozenlake-4x4": 0.08, "frozenlake-5x5": 0.10, "frozenlake-6x6": 0.12, "frozenlake-7x7": 0.16, "frozenlake-9x9": 0.16, "frozenlake-10x10": 0.10, "BabyAI-GoToLocal-v0": 0.08, "BabyAI-GoToLocalS8N7-v0": 0.05, "BabyAI-GoToLocalS6N4-v0": 0.03, "BabyAI-GoToObj-v0": 0.04, "BabyAI-GoToObjS4-v0": 0.02, "BabyAI-GoToObjS6-v1": 0.03, "MiniGrid-GoToObject-6x6-N2-v0": 0.02, "MiniGrid-GoToObject-8x8-N2-v0": 0.03, "MiniGrid-Empty-6x6-v0": 0.01, "MiniGrid-Empty-Random-6x6-v0": 0.01, "BabyAI-PickupDist-v0": 0.45, "BabyAI-PickupLoc-v0": 0.35}'
fi
export OMP_NUM_THREADS=1
python scripts/pretrain_tiny.py --out $D/model --init vlmagent/assets/vlmagent-tiny --threads 1 \
    --samples 30000 --steps 1500 --lr 1e-3 --warmup 50 --seed 7 --decision-weight 1.0 \
    --corpus "{\"minigrid_reasoning\": \"ahead_first\", \"task_weights\": {$W}$S}" > $D/pretrain.log
python bench/answers.py --env frozenlake --env gotoredballgrey --env fetch --episodes 100 \
    --set model=$D/model --threads 1 > $D/answers.log
python bench/tokenizer.py --model-dir $D/model --env gotoredballgrey --env frozenlake --env fetch \
    --episodes 200 > $D/zeroshot.log
