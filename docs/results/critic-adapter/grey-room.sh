#!/bin/bash
# The shipped critic (run.sh) reads FrozenLake and Fetch (its head's correlation with minus
# the distance 0.660 and 0.636) but not GoToRedBallGrey (0.189). Hypothesis: nothing in its
# corpus looks like GoToRedBallGrey's states (one object to find among seven of one color
# in a room larger than the view; GoTo scenes are 22% of the corpus, pickups 54%). The same
# critic training on a copy of v5 with the corpus's new GoToAmongGrey scenes
# (vlmagent.pretrain.grey_room: never a red ball) at 20% (weight 0.30) and the pickups down (GoTo 46%,
# pickups 30%, FrozenLake 24% as before); then the same bench/critic.py reading on every
# env. From the repository root:
#   bash docs/results/critic-adapter/grey-room.sh
set -e
D=docs/results/critic-adapter
M=$D/v5-grey
export OMP_NUM_THREADS=1
rm -rf $M && cp -r vlmagent/assets/vlmagent-tiny $M
python scripts/pretrain_critic.py --model $M --steps 3000 --samples 20000 --threads 1 --corpus \
    '{"source_weights": {"frozenlake-4x4": 0.04, "frozenlake-5x5": 0.05, "frozenlake-6x6": 0.06, "frozenlake-7x7": 0.08, "frozenlake-9x9": 0.08, "frozenlake-10x10": 0.05, "vlmagent/GoToAmongGrey-v0": 0.30, "BabyAI-GoToLocal-v0": 0.15, "BabyAI-GoToLocalS8N7-v0": 0.05, "BabyAI-GoToLocalS6N4-v0": 0.03, "BabyAI-GoToObj-v0": 0.04, "BabyAI-GoToObjS4-v0": 0.02, "BabyAI-GoToObjS6-v1": 0.03, "MiniGrid-GoToObject-6x6-N2-v0": 0.02, "MiniGrid-GoToObject-8x8-N2-v0": 0.03, "MiniGrid-Empty-6x6-v0": 0.01, "MiniGrid-Empty-Random-6x6-v0": 0.01, "BabyAI-PickupDist-v0": 0.25, "BabyAI-PickupLoc-v0": 0.20}}' \
    > $D/grey-pretrain-critic.log
for E in gotoredballgrey fetch frozenlake; do
    python bench/critic.py --env $E --target distance --episodes 128 --set model=$M \
        --set critic=adapter --set lora_layers=2 > $D/grey-distance-$E.log
done
