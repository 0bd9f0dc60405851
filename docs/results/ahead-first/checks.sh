#!/bin/bash
# Issue 30's part 3-4 checks on the ahead-first model (the same as v5's,
# docs/results/candidate-v5/eval_v5.sh), each writing the file beside this one: zero-shot
# against the bundled v5 on the same 200 episodes per env (paired), the anatomy of Fetch's
# failures, and oracle cloning. From the repository root:
#   bash docs/results/ahead-first/checks.sh
set -e
M=docs/results/ahead-first/model
D=docs/results/ahead-first
export OMP_NUM_THREADS=1
python bench/tokenizer.py --model-dir $M --env frozenlake --env gotoredballgrey --env fetch --episodes 200 > $D/zeroshot.log
python bench/anatomy.py --env fetch --model $M --episodes 200 > $D/anatomy-fetch.log
python bench/capacity.py --env gotoredballgrey --states 2048 --steps 1024 --lr 3e-3 --set model=$M > $D/capacity.log
