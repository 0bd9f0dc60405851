#!/bin/bash
# The generate-heavy continuation stage (a candidate after bundled model v5, not shipped) and
# its check; run from the repository root: bash docs/results/generate-continuation/run.sh
set -e
D=docs/results/generate-continuation
export OMP_NUM_THREADS=1
python scripts/pretrain_tiny.py --out $D/model --init vlmagent/assets/vlmagent-tiny --threads 1 \
    --samples 30000 --steps 1500 --lr 1e-3 --warmup 50 --seed 7 \
    --corpus '{"task_weights": {"action": 0.3, "generate": 0.5, "caption": 0.03, "spatial": 0.05, "closer": 0.06, "compare": 0.0, "trap": 0.06}}' > $D/pretrain.log
python bench/answers.py --episodes 100 --set model=$D/model --threads 1 > $D/answers.log
