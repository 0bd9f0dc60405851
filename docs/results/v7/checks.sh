#!/bin/bash
# Issue 30's checks on v7 (docs/results/v7/model, built by run.sh). Its policy weights are
# v6's (the same model.safetensors: checked here), so every policy check of v6
# (docs/results/v6/, docs/results/action-share/a38/) is v7's; what is new is the critic:
# bench/critic.py, the shipped head's predictions against minus the distance to success on
# held-out oracle states, per env, at evaluation seeds 0 and 1 (v6's critic was read on the
# same two seeds, docs/results/v6/critic-distance-*.log). From the repository root:
#   bash docs/results/v7/checks.sh
set -e
D=docs/results/v7
M=$D/model
export OMP_NUM_THREADS=1
a=$(sha256sum < $M/model.safetensors); b=$(sha256sum < docs/results/v6/model/model.safetensors)
if [ "$a" != "$b" ]; then echo "v7's weights are not v6's" >&2; exit 1; fi
echo "v7 policy weights = v6's (sha256 ${a:0:16})" > $D/same-weights.log
for S in 0 1; do
    for E in gotoredballgrey frozenlake fetch; do
        python bench/critic.py --env $E --target distance --episodes 128 --seed $S \
            --set model=$M --set critic=adapter --set lora_layers=2 \
            > $D/critic-distance-$E-seed$S.log
    done
done
