"""Pretraining's speed at 1 and 2 torch threads, side by side, and whether they train the same.

Issue 30 asks that pretraining the bundled model take at most 90 minutes on 2 cores; its
runs so far were timed at one thread beside other jobs. Each measurement runs
``scripts/pretrain_tiny.py`` in a subprocess (the same short recipe for both: ``--samples``
corpus samples, ``--steps`` optimizer steps, the corpus mix of ``--corpus``, default the
bundled model's) with ``VLMAGENT_THREADS`` fixed to the count; the figure is the run's own
``train_seconds`` (corpus generation is timed apart, ``corpus_seconds``: it is single
threaded). The counts alternate ``--repeat`` times, so both see the same machine; run it on
a quiet machine. The last line also says whether the two counts wrote the same weights
(floating-point sums may be ordered differently with more threads).

Run: ``python bench/pretrain_speed.py [--samples 2000] [--steps 80] [--repeat 1]
[--corpus JSON] [--init DIR] [--decision-weight W]``; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_once(threads: int, args: argparse.Namespace, out: Path) -> dict:
    cmd = [sys.executable, str(ROOT / "scripts" / "pretrain_tiny.py"), "--out", str(out),
           "--threads", str(threads), "--samples", str(args.samples), "--steps",
           str(args.steps), "--warmup", "10", "--log-every", str(args.steps)]
    if args.corpus:
        cmd += ["--corpus", args.corpus]
    if args.init:
        cmd += ["--init", args.init]
    if args.decision_weight:
        cmd += ["--decision-weight", str(args.decision_weight)]
    env = {**os.environ, "VLMAGENT_THREADS": str(threads), "OMP_NUM_THREADS": str(threads),
           "HF_HUB_OFFLINE": "1"}
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    record = json.loads((out / "pretrain.json").read_text())
    digest = hashlib.sha256((out / "model.safetensors").read_bytes()).hexdigest()[:16]
    return {"threads": threads, "train_seconds": record["train_seconds"],
            "corpus_seconds": record["corpus_seconds"],
            "steps_per_s": round(args.steps / record["train_seconds"], 3),
            "final_loss": record["final_loss"], "weights": digest}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--corpus", default=None, metavar="JSON")
    ap.add_argument("--init", default=None, metavar="DIR",
                    help="continue from this model (e.g. the bundled one) instead of scratch")
    ap.add_argument("--decision-weight", type=float, default=0.0)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeat):
            for threads in (1, 2):
                row = run_once(threads, args, Path(tmp) / f"t{threads}-{r}")
                rows.append(row)
                print(f"{threads} thread(s): {row['steps_per_s']:.3f} steps/s "
                      f"({row['train_seconds']:.1f} s for {args.steps} steps; corpus "
                      f"{row['corpus_seconds']:.1f} s), final loss {row['final_loss']:.5f}",
                      flush=True)

    def mean(t: int) -> float:
        return sum(x["steps_per_s"] for x in rows if x["threads"] == t) / args.repeat

    same = len({x["weights"] for x in rows}) == 1
    print(f"2 threads / 1 thread: {mean(2) / mean(1):.2f}x steps/s; "
          f"same weights: {'yes' if same else 'no'}")
    print(json.dumps({"machine": f"{platform.machine()} {os.cpu_count()} cores",
                      "samples": args.samples, "steps": args.steps, "rows": rows,
                      "speedup_2_over_1": round(mean(2) / mean(1), 3), "same_weights": same}))


if __name__ == "__main__":
    main()
