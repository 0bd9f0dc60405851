#!/bin/bash
# A longer generate-heavy stage from bundled model v5, with the action samples nearer v5's
# share (v5: action 60%, generate 13%; the 1,500-step candidate of
# docs/results/generate-continuation: 30% / 50%): 3,000 steps on 60,000 samples, action 50%,
# generate 40%. Then bench/answers.py on the three envs (generate vs score, 100 paired
# episodes each), and the pairing against the 1,500-step candidate. From the repository root:
#   bash docs/results/generate-longer/run.sh
set -e
D=docs/results/generate-longer
export OMP_NUM_THREADS=1
python scripts/pretrain_tiny.py --out $D/model --init vlmagent/assets/vlmagent-tiny --threads 1 \
    --samples 60000 --steps 3000 --lr 1e-3 --warmup 50 --seed 8 \
    --corpus '{"task_weights": {"action": 0.5, "generate": 0.4, "caption": 0.02, "spatial": 0.03, "closer": 0.03, "compare": 0.0, "trap": 0.02}}' > $D/pretrain.log
python bench/answers.py --episodes 100 --set model=$D/model --threads 1 > $D/answers.log
