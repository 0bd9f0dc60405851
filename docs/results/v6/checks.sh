#!/bin/bash
# Issue 30's checks on the v6 candidate (docs/results/v6/model, built by run.sh), each writing
# the file beside this one. Its policy weights are the action-share stage's exactly
# (run.sh's second stage is that run's settings: the sha256 of model.safetensors is
# compared first), so the zero-shot (tokenizer.py) and generate (answers.py) checks are
# that folder's logs; here: the critic it ships (bench/critic.py, the head's predictions
# against minus the distance on held-out oracle states), Fetch's failures, oracle cloning.
# From the repository root:
#   bash docs/results/v6/checks.sh STAGE_FOLDER      # e.g. docs/results/action-share/a45fl
set -e
S=${1:?the action-share folder whose stage v6 is}
D=docs/results/v6
M=$D/model
export OMP_NUM_THREADS=1
a=$(sha256sum < $M/model.safetensors); b=$(sha256sum < $S/model/model.safetensors)
if [ "$a" != "$b" ]; then echo "v6's weights are not $S's" >&2; exit 1; fi
echo "v6 policy weights = $S/model's (sha256 ${a:0:16})" > $D/same-weights.log
for E in gotoredballgrey fetch frozenlake; do
    python bench/critic.py --env $E --target distance --episodes 128 --set model=$M \
        --set critic=adapter --set lora_layers=2 > $D/critic-distance-$E.log
done
python bench/anatomy.py --env fetch --model $M --episodes 200 > $D/anatomy-fetch.log
python bench/capacity.py --env gotoredballgrey --states 2048 --steps 1024 --lr 3e-3 \
    --set model=$M > $D/capacity.log
