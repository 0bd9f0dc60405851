#!/bin/bash
# Does reasoning that says which move a trap rules out close FrozenLake's generate gap? The
# generate-heavy continuation stage of docs/results/generate-continuation/run.sh (same init,
# seed, mix, steps and lr) with one change: the corpus's trap_conclusions. Then both stages'
# generating policies on the same 100 FrozenLake episodes. From the repository root:
#   bash docs/results/trap-conclusions/run.sh
set -e
D=docs/results/trap-conclusions
C=docs/results/generate-continuation
export OMP_NUM_THREADS=1
python scripts/pretrain_tiny.py --out $D/model --init vlmagent/assets/vlmagent-tiny --threads 1 \
    --samples 30000 --steps 1500 --lr 1e-3 --warmup 50 --seed 7 \
    --corpus '{"trap_conclusions": true, "task_weights": {"action": 0.3, "generate": 0.5, "caption": 0.03, "spatial": 0.05, "closer": 0.06, "compare": 0.0, "trap": 0.06}}' > $D/pretrain.log
for M in $D $C; do
    python bench/answers.py --env frozenlake --episodes 100 --set model=$M/model --threads 1 \
        > $D/answers-frozenlake-$(basename $M).log
done
python bench/answers.py --pair $D/answers-frozenlake-trap-conclusions.log $D/answers-frozenlake-generate-continuation.log > $D/paired.log
