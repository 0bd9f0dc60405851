#!/bin/bash
# curves.sh's critic setting with the critic trained with the grey rooms (grey-room.sh:
# its head reads GoToRedBallGrey, correlation 0.603 with minus the distance, where the
# first critic's read 0.189), on the same episodes: does a critic that reads the state
# change what PPO learns there? From the repository root:
#   bash docs/results/critic-adapter/curves-grey.sh
set -e
D=docs/results/critic-adapter
export OMP_NUM_THREADS=1
for E in gotoredballgrey frozenlake fetch; do
    python bench/learning.py --env $E --seeds 1,2,3 --budgets 4096,16384 --episodes 100 \
        --threads 1 --set model=$D/v5-grey --set critic=adapter --out $D/curves/critic-grey \
        > $D/curves-critic-grey-$E.log
done
