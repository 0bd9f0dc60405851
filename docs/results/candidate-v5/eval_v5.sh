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
for e in fetch gotoredballgrey frozenlake; do python bench/critic.py --env $e --model $M --target distance --episodes 128 > $D/critic-distance-$e.log; done
python bench/priors.py --set model=$M > $D/priors.log
# Native learnability (one VLM run per env and seed, ~35-80 min each; the CNN and random
# cells are the committed ones of docs/results/native, copied into the grid first):
#   for e in fetch gotoredballgrey; do mkdir -p runs/grid/learn-v5/$e/curves; for s in 1 2 3; do
#     cp -r docs/results/native/$e/{cnn,random}-seed$s runs/grid/learn-v5/$e/
#     cp -r docs/results/native/$e/curves/cnn-seed$s runs/grid/learn-v5/$e/curves/; done; done
#   python bench/learnability.py --env ENV --actions native --agents vlm,zeroshot --model $M --set prior_cutoff=12 --out runs/grid/learn-v5 --threads 1
#   (prior_cutoff 12: the default preset's when these ran; 24 since)
#   python bench/learnability.py --env ENV --actions native --seeds N --report --out runs/grid/learn-v5
