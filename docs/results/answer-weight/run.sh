#!/bin/bash
# v6's generating policy writes FrozenLake answers about 0.085 below its scores (200
# episodes: -0.050 at evaluation seed 0, -0.120 at seed 1), the one part-1 check it fails;
# earlier (docs/experiments.md, "The answer's deciding token") the answer after the
# reasoning stepped into an adjacent trap 3x as often as the scoring policy, and a decision
# weight of 1 (v6's) had halved that from weight 0. Hypothesis: a larger weight on the
# answer's action closes the rest. v6's second stage exactly (the action-share run a38:
# same init v5, corpus seed, steps, lr, task mix, ahead_first) with --decision-weight W;
# then part 1's 100 paired episodes per env at evaluation seeds 0 and 1 (bench/answers.py),
# FrozenLake first (the check it is for). From the repository root:
#   bash docs/results/answer-weight/run.sh 2
set -e
W=${1:?decision weight, e.g. 2}
D=docs/results/answer-weight/w$W
mkdir -p $D
export OMP_NUM_THREADS=1
C=$(python -c "import json; from vlmagent.pretrain.recipe import ANSWERS_STAGE as s; print(json.dumps(s['corpus_overrides']))")
python scripts/pretrain_tiny.py --out $D/model --init docs/results/candidate-v5/model --threads 1 \
    --samples 30000 --steps 1500 --lr 1e-3 --warmup 50 --seed 7 --decision-weight $W \
    --corpus "$C" > $D/pretrain.log
for S in 0 1; do
    python bench/answers.py --env frozenlake --episodes 100 --seed $S --set model=$D/model \
        --threads 1 > $D/answers-frozenlake-seed$S.log
done
for S in 0 1; do
    python bench/answers.py --env gotoredballgrey --env fetch --episodes 100 --seed $S \
        --set model=$D/model --threads 1 > $D/answers-minigrid-seed$S.log
done
