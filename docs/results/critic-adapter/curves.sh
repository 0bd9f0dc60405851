#!/bin/bash
# Issue 30 part 2's learning curves: the default preset with the critic shipped with the
# model (--critic adapter, its adapters and head trained on the corpus: run.sh) against the
# default preset as it is (the shared critic: a value head on the policy's detached
# features, from scratch), the same model folder (v5 + its critic/) for both, so the
# zero-shot policy is the same. One run per env and seed to 16,384 env steps, the
# checkpoints at 4,096 and 16,384 each against zero-shot on the same 100 episodes per seed
# (bench/learning.py). From the repository root, one process per setting:
#   bash docs/results/critic-adapter/curves.sh critic    # and: ... curves.sh default
# MODEL and OUT (optional): another model folder, and the folder for its logs and curves/.
set -e
S=${1:?setting: critic or default}
M=${2:-docs/results/critic-adapter/v5}
D=${3:-docs/results/critic-adapter}
case $S in
  critic) EXTRA="--set critic=adapter" ;;
  default) EXTRA="" ;;
  *) echo "unknown setting $S" >&2; exit 2 ;;
esac
export OMP_NUM_THREADS=1
for E in gotoredballgrey frozenlake fetch; do
    python bench/learning.py --env $E --seeds 1,2,3 --budgets 4096,16384 --episodes 100 \
        --threads 1 --set model=$M $EXTRA --out $D/curves/$S > $D/curves-$S-$E.log
done
