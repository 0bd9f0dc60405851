#!/bin/bash
# The bundled model v7: v6's weights (its two stages, PretrainConfig.bundled()) and a critic
# with adapters on all 4 decoder layers (recipe.CRITIC_OPTIONS "layers": 4; v6's had the
# top 2; docs/results/v6/critic-layers4.sh measured it first). `python
# scripts/pretrain_tiny.py --out DIR` trains all of it from scratch; this resumes from v6's
# folder, whose two stages are this recipe's, so only the critic trains. From the
# repository root:
#   bash docs/results/v7/run.sh
set -eo pipefail
D=docs/results/v7
export OMP_NUM_THREADS=1
python scripts/pretrain_tiny.py --out $D/model --threads 1 --resume-from docs/results/v6/model \
    > $D/pretrain.log
