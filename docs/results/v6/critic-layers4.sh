#!/bin/bash
# v6's shipped critic reads FrozenLake and GoToRedBallGrey (its head's correlation with minus
# the distance 0.632 and 0.582) but not Fetch (0.328, held-out line R^2 0.003), where the
# same critic recipe on v5 had 0.617. The critic's adapters sit on the top 2 decoder layers,
# over layers v6's answers stage has changed. Hypothesis: with adapters on all 4 layers the
# critic reads Fetch again. The same training otherwise (steps, samples, seed, corpus), on a
# copy of v6 without its critic; then the same bench/critic.py reading. From the repository
# root:
#   bash docs/results/v6/critic-layers4.sh
# Run at d8add21, before pretrain_critic seeded its adapters' init (65c6b21): today's code
# trains another critic from these settings (v7's is the seeded one: docs/results/v7/).
set -e
D=docs/results/v6
M=$D/critic-layers4
export OMP_NUM_THREADS=1
rm -rf $M && mkdir -p $M && cp $D/model/*.json $D/model/model.safetensors $M/
C=$(python -c "import json; from vlmagent.pretrain.recipe import CRITIC_OPTIONS as c; print(json.dumps(c['corpus_overrides']))")
python scripts/pretrain_critic.py --model $M --layers 4 --steps 3000 --samples 20000 \
    --threads 1 --corpus "$C" > $D/critic-layers4-pretrain.log
for E in fetch gotoredballgrey frozenlake; do
    python bench/critic.py --env $E --target distance --episodes 128 --set model=$M \
        --set critic=adapter --set lora_layers=2 > $D/critic-layers4-distance-$E.log
done
