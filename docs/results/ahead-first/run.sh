#!/bin/bash
# Fetch's generating policy writes a wrong reasoning (bench/reasoning.py --env fetch, the
# decision-weight model: its reasoning is the corpus's in 12% of states; facing a wrong
# object it writes "The yellow ball is 1 step ahead of me." and picks up, 0.147 of the time,
# where the scoring policy never does). Hypothesis: MiniGrid's reasoning in the
# 'ahead_first' style (vlmagent.pretrain.minigrid_scenes.REASONING_STYLES) is easier to write
# right. The decision-weight stage exactly (docs/results/decision-weight/run.sh: same init,
# corpus seed, mix, steps, lr, --decision-weight 1) with one change, the corpus's
# minigrid_reasoning; then the same 100 episodes per env as that model, paired with it, and
# bench/reasoning.py on Fetch. From the repository root:
#   bash docs/results/ahead-first/run.sh
set -e
D=docs/results/ahead-first
B=docs/results/decision-weight
export OMP_NUM_THREADS=1
python scripts/pretrain_tiny.py --out $D/model --init vlmagent/assets/vlmagent-tiny --threads 1 \
    --samples 30000 --steps 1500 --lr 1e-3 --warmup 50 --seed 7 --decision-weight 1.0 \
    --corpus '{"minigrid_reasoning": "ahead_first", "task_weights": {"action": 0.3, "generate": 0.5, "caption": 0.03, "spatial": 0.05, "closer": 0.06, "compare": 0.0, "trap": 0.06}}' > $D/pretrain.log
python bench/answers.py --env fetch --env gotoredballgrey --episodes 100 --set model=$D/model \
    --threads 1 > $D/answers-minigrid.log
python bench/answers.py --pair $D/answers-minigrid.log $B/answers-minigrid.log > $D/paired-minigrid.log
python bench/reasoning.py --env fetch --episodes 20 --set model=$D/model --threads 1 > $D/reasoning-fetch.log
python bench/answers.py --env frozenlake --episodes 100 --set model=$D/model --threads 1 \
    > $D/answers-frozenlake.log
python bench/answers.py --pair $D/answers-frozenlake.log $B/answers-frozenlake.log > $D/paired-frozenlake.log
