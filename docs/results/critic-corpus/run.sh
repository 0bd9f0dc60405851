#!/bin/bash
# Issue 30, part 2: can a critic pretrained on the corpus (other gridworlds) read the
# benchmark envs' states? The value path (LoRA on the top two layers of bundled model v5 +
# the value head, the input not detached) trained on the action states of 20,000 corpus
# samples and their value targets, 3,000 steps; then scored on the states the zero-shot
# policy visits in 128 episodes of each env, against each state's distance to success (a
# ridge fit of its value input, fitted on 64 episodes, R^2 on the other 64; its head's own
# correlation with minus the distance). From the repository root:
#   bash docs/results/critic-corpus/run.sh ENV
set -e
export OMP_NUM_THREADS=1
python bench/critic.py --env "$1" --target distance --episodes 128 --tune 3000 \
    --tune-corpus 20000 > docs/results/critic-corpus/$1.log 2>&1
