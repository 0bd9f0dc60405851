#!/bin/bash
# Issue 30 part 2's learning curves for v7's critic: docs/results/critic-adapter/curves.sh
# (the default preset with the critic shipped with the model, --critic adapter, against the
# default preset as it is; one run per env and seed to 16,384 env steps, the checkpoints at
# 4,096 and 16,384 each against zero-shot on the same 100 episodes per seed) on v7's folder,
# the same for both settings; then `python bench/learning.py --pair A B`. From the
# repository root, one process per setting (run here: default first, then the critic's
# envs split over the two cores, the same commands):
#   bash docs/results/v7/curves.sh critic    # and: ... curves.sh default
exec bash docs/results/critic-adapter/curves.sh "${1:?setting: critic or default}" \
    docs/results/v7/model docs/results/v7
