#!/bin/bash
# Issue 30 part 2: the critic as the model ships it. bench/critic.py's corpus-trained value
# path (docs/results/critic-corpus: LoRA on the top two layers + the value head, trained on
# the corpus's action states) read FrozenLake's and Fetch's states (its head's correlation
# with minus the distance 0.654 and 0.611), but it shared the policy's adapters. Here it is
# the critic's own adapters (--critic adapter), trained once by scripts/pretrain_critic.py
# on a copy of the bundled v5 (the same 20,000 samples' action states, 3,000 steps; raw
# value targets, not standardised) and written to its critic/ folder; then bench/critic.py
# reads the shipped head on each env's held-out oracle states (against minus the
# distance) and on the zero-shot policy's Monte Carlo returns. From the repository root:
#   bash docs/results/critic-adapter/run.sh
set -e
D=docs/results/critic-adapter
export OMP_NUM_THREADS=1
rm -rf $D/v5 && cp -r vlmagent/assets/vlmagent-tiny $D/v5
python scripts/pretrain_critic.py --model $D/v5 --steps 3000 --samples 20000 --threads 1 > $D/pretrain-critic.log
for E in frozenlake fetch gotoredballgrey; do
    python bench/critic.py --env $E --target distance --episodes 128 --set model=$D/v5 \
        --set critic=adapter --set lora_layers=2 > $D/distance-$E.log
done
