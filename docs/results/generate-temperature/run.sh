#!/bin/bash
# Is the generating policy's gap on FrozenLake its sampling temperature? The generate-heavy
# candidate (docs/results/generate-continuation/model) on the same 100 FrozenLake episodes
# at temperature 0.5 and 0.25 (the scoring policy is unchanged: temperature is generation's),
# each paired with temperature 1. From the repository root:
#   bash docs/results/generate-temperature/run.sh
set -e
D=docs/results/generate-temperature
M=docs/results/generate-continuation/model
export OMP_NUM_THREADS=1
[ -f $D/answers-t1.log ] || python bench/answers.py --env frozenlake --episodes 100 --set model=$M --threads 1 > $D/answers-t1.log
for T in 0.5 0.25; do
    python bench/answers.py --env frozenlake --episodes 100 --set model=$M --set temperature=$T \
        --threads 1 > $D/answers-t$T.log
    python bench/answers.py --pair $D/answers-t$T.log $D/answers-t1.log > $D/paired-t$T.log
done
