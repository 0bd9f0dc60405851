#!/bin/bash
cd /work/main
while [ ! -f runs/p30/v5/pretrain.json ]; do sleep 15; done
export OMP_NUM_THREADS=1
(.venv/bin/python -W ignore bench/binding.py --model runs/p30/v5 --env fetch --episodes 0 --lookups 300 --pickups 1500 --threads 1 > runs/p30/v5-binding.log 2>&1; \
 .venv/bin/python -W ignore bench/tokenizer.py --model-dir runs/p30/v5 --env frozenlake --env gotoredballgrey --episodes 200 > runs/p30/v5-zeroshot.log 2>&1) &
(while pgrep -f "bench/textonly.py" > /dev/null; do sleep 10; done; \
 .venv/bin/python -W ignore bench/anatomy.py --env fetch --model runs/p30/v5 --episodes 200 > runs/p30/v5-anatomy.log 2>&1) &
wait
