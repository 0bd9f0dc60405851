#!/bin/bash
# Does the generating policy step into traps because its answer's one deciding token weighs
# 1/20 of a generate sample's loss? bench/reasoning.py on the generate-heavy candidate: after
# its reasoning, its answer moves into an adjacent trap with probability 0.037 where the
# scoring policy's does with 0.008. The candidate's stage exactly (same init, corpus seed,
# mix, steps, lr: docs/results/generate-continuation/run.sh) with one change,
# --decision-weight 1 (the action given its reasoning, scored as an action sample, added to
# each generate sample's loss); then both models on the same 100 FrozenLake episodes, and
# bench/reasoning.py on both. From the repository root:
#   bash docs/results/decision-weight/run.sh
set -e
D=docs/results/decision-weight
C=docs/results/generate-continuation
export OMP_NUM_THREADS=1
python scripts/pretrain_tiny.py --out $D/model --init vlmagent/assets/vlmagent-tiny --threads 1 \
    --samples 30000 --steps 1500 --lr 1e-3 --warmup 50 --seed 7 --decision-weight 1.0 \
    --corpus '{"task_weights": {"action": 0.3, "generate": 0.5, "caption": 0.03, "spatial": 0.05, "closer": 0.06, "compare": 0.0, "trap": 0.06}}' > $D/pretrain.log
python bench/answers.py --env frozenlake --episodes 100 --set model=$D/model --threads 1 \
    > $D/answers-frozenlake.log
# The candidate's run of the same episodes (with each episode's returns): trap-conclusions/.
python bench/answers.py --pair $D/answers-frozenlake.log \
    docs/results/trap-conclusions/answers-frozenlake-generate-continuation.log > $D/paired.log
for M in $D $C; do
    python bench/reasoning.py --env frozenlake --episodes 20 --set model=$M/model --threads 1 \
        > $D/reasoning-$(basename $M).log
done
python bench/answers.py --env fetch --env gotoredballgrey --episodes 100 --set model=$D/model \
    --threads 1 > $D/answers-minigrid.log
