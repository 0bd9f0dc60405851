#!/bin/bash
# Issue 30 part 2's learning curves for v7's critic: the default preset with the critic
# shipped with the model (--critic adapter: its own adapters on all 4 layers and its head,
# trained on the corpus: run.sh) against the default preset as it is (the shared critic, a
# value head from scratch on the policy's detached features), the same model folder for
# both, so the zero-shot policy is the same. One run per env and seed to 16,384 env steps,
# the checkpoints at 4,096 and 16,384 each against zero-shot on the same 100 episodes per
# seed (bench/learning.py); then `python bench/learning.py --pair A B`. From the repository
# root, one process per setting:
#   bash docs/results/v7/curves.sh critic    # and: ... curves.sh default
set -e
S=${1:?setting: critic or default}
D=docs/results/v7
case $S in
  critic) EXTRA="--set critic=adapter" ;;
  default) EXTRA="" ;;
  *) echo "unknown setting $S" >&2; exit 2 ;;
esac
export OMP_NUM_THREADS=1
for E in gotoredballgrey frozenlake fetch; do
    python bench/learning.py --env $E --seeds 1,2,3 --budgets 4096,16384 --episodes 100 \
        --threads 1 --set model=$D/model $EXTRA --out $D/curves/$S > $D/curves-$S-$E.log
done
