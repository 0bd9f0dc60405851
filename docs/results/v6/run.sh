#!/bin/bash
# The bundled model v6: PretrainConfig.bundled() (python scripts/pretrain_tiny.py --out DIR
# --threads 1 trains it from scratch, in one command). Its first stage is v5 exactly (the
# same settings; docs/results/candidate-v5/model is v5's folder), so this resumes from there
# and trains the rest: the second stage (answers, ahead first: the action-share run a38's
# settings) and the critic. Step 1 records whether today's code still trains v5's first
# stage: the loss at step 250 of a fresh run against v5's (pretrain.json history), to the
# printed digits; then that run stops (2026-12-25: 2.1198 against 2.1190, not the same;
# v5 was trained from uncommitted code, b5989d25+dirty, so the cause is not bisected; the
# corpus stream is v5's, its first 2,000 samples compared). Run here as two processes side
# by side, the same commands.
# From the repository root:
#   bash docs/results/v6/run.sh
set -eo pipefail
D=docs/results/v6
V5=docs/results/candidate-v5/model
export OMP_NUM_THREADS=1
if ! grep -q "^stage 1 at step 250" $D/stage1-check.log 2>/dev/null; then
    python scripts/pretrain_tiny.py --out /tmp/v6-stage1-check --threads 1 2>&1 | while read -r line; do
        echo "$line"
        case $line in "step 250/"*) pkill -f "out /tmp/v6-stage1-check" || true; break ;; esac
    done > $D/stage1-check.log || true
    python - $V5 $D/stage1-check.log <<'PY' | tee -a $D/stage1-check.log
import json, sys
want = json.load(open(f"{sys.argv[1]}/pretrain.json"))["history"][0]
line = [l for l in open(sys.argv[2]) if l.startswith("step 250/")][0]
got = float(line.split("loss ")[1].split()[0])
ok = f"{want['loss']:.4f}" == f"{got:.4f}"
print(f"stage 1 at step 250: loss {got:.4f}, v5's {want['loss']:.4f}: {'same' if ok else 'DIFFERENT'}")
PY
fi
python scripts/pretrain_tiny.py --out $D/model --threads 1 --resume-from $V5 > $D/pretrain.log
