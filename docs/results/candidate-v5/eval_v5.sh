#!/bin/bash
# The candidate model's checks (docs/experiments.md), each writing the file beside this one.
# Run from the repository root: bash docs/results/candidate-v5/eval_v5.sh
set -e
M=docs/results/candidate-v5/model
D=docs/results/candidate-v5
export OMP_NUM_THREADS=1
python bench/binding.py --model $M --env fetch --episodes 0 --lookups 300 --pickups 1500 --threads 1 > $D/binding.log
python bench/anatomy.py --env fetch --model $M --episodes 200 > $D/anatomy-fetch.log
python bench/anatomy.py --env fetch --episodes 200 > $D/anatomy-fetch-bundled.log
python bench/tokenizer.py --model-dir $M --env frozenlake --env gotoredballgrey --episodes 200 > $D/zeroshot.log
python bench/tokenizer.py --model-dir $M --env fetch --episodes 200 > $D/zeroshot-fetch.log
python bench/answers.py --episodes 100 --set model=$M --threads 1 > $D/answers.log
python bench/capacity.py --env gotoredballgrey --states 2048 --steps 1024 --lr 3e-3 --set model=$M > $D/capacity.log
python bench/answers.py --episodes 100 --set model=$M --set top_p=0.8 --threads 1 > $D/answers-top-p-0.8.log
for e in fetch gotoredballgrey frozenlake; do python bench/critic.py --env $e --model $M --envs 16 --steps 256 > $D/critic-$e.log; done
