#!/bin/bash
# Issue 30's checks on the v6 candidate (docs/results/v6/model, built by run.sh), each writing
# a log beside this file. Its policy weights are those of the action-share run its second
# stage repeats (STAGE: the same settings, from the same v5; the sha256 of model.safetensors
# is compared), so the policy's checks run on that folder, while v6's critic still trains:
#   policy  Fetch's failures (bench/anatomy.py), oracle cloning (bench/capacity.py), and the
#           generating policy against the scoring one on 100 episodes per env that chose no
#           variant (evaluation seed 1; STAGE's answers.log, seed 0, is where the variants
#           were compared, so its gaps carry the choice's selection)
#   critic  the critic v6 ships (bench/critic.py: the head's predictions against minus the
#           distance to success on held-out oracle states, per env)
# STAGE's zeroshot.log (bench/tokenizer.py, 200 paired episodes against v5) is the zero-shot
# check. From the repository root:
#   bash docs/results/v6/checks.sh policy docs/results/action-share/a38
#   bash docs/results/v6/checks.sh critic docs/results/action-share/a38
set -e
PART=${1:?policy or critic}
S=${2:?the action-share folder whose stage v6 repeats}
D=docs/results/v6
M=$D/model
export OMP_NUM_THREADS=1
case $PART in
  policy)
    python bench/anatomy.py --env fetch --model $S/model --episodes 200 > $D/anatomy-fetch.log
    python bench/answers.py --env frozenlake --env gotoredballgrey --env fetch --episodes 100 \
        --seed 1 --set model=$S/model --threads 1 > $D/answers-seed1.log
    python bench/capacity.py --env gotoredballgrey --states 2048 --steps 1024 --lr 3e-3 \
        --set model=$S/model > $D/capacity.log ;;
  critic)
    a=$(sha256sum < $M/model.safetensors); b=$(sha256sum < $S/model/model.safetensors)
    if [ "$a" != "$b" ]; then echo "v6's weights are not $S's" >&2; exit 1; fi
    echo "v6 policy weights = $S/model's (sha256 ${a:0:16})" > $D/same-weights.log
    for E in gotoredballgrey fetch frozenlake; do
        python bench/critic.py --env $E --target distance --episodes 128 --set model=$M \
            --set critic=adapter --set lora_layers=2 > $D/critic-distance-$E.log
    done ;;
  *) echo "policy or critic, not $PART" >&2; exit 2 ;;
esac
