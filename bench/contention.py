"""The main job on a busy machine: env steps/s quiet and beside 1 and 2 CPU-bound processes,
with torch's fixed thread count (``VLMAGENT_THREADS=torch``, what vlmagent did before it
adapted) and with the adaptive count (``auto``, the default; :mod:`vlmagent.threads`).

Each measurement runs ``vlmagent train --env fetch`` (every default but ``--total-steps``,
no closing evaluation) in a subprocess, with N busy-looping Python processes started a
second before it and killed after it; the figure is the run's own ``sps`` (env steps over
training time, model loading excluded). The two modes alternate at every load, so they
see the same machine. Goal (issue 20): beside one competing process at least 50% of the
quiet speed, beside two at least 25%, quiet unchanged.

Run: ``python bench/contention.py [--steps 1024] [--repeat 1] [--loads 0,1,2]
[-- extra train options]``; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MODES = {"before": "torch", "after": "auto"}
GOALS = {1: 0.50, 2: 0.25}


def run_job(mode: str, load: int, steps: int, extra: list[str]) -> dict[str, float]:
    from vlmagent.rundir import RunDir

    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(load)]
    try:
        time.sleep(1.0)
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "run"
            env = {**os.environ, "VLMAGENT_THREADS": mode, "HF_HUB_OFFLINE": "1"}
            env.pop("OMP_NUM_THREADS", None)
            cmd = [sys.executable, "-m", "vlmagent", "train", "--env", "fetch",
                   "--total-steps", str(steps), "--final-eval-episodes", "0",
                   "--out", str(out), *extra]
            res = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if res.returncode != 0:
                sys.exit(f"train failed: {res.stderr.strip().splitlines()[-1:]}")
            lines = [json.loads(x) for x in RunDir(out).metrics.read_text().splitlines()]
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    return {"sps": float(lines[-1]["sps"]),
            "threads_at_end": int(lines[-1].get("threads", 0)),
            "notes": sum("note: other processes" in x for x in res.stderr.splitlines())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1024, help="env steps per run")
    ap.add_argument("--repeat", type=int, default=1, help="runs per (mode, load); best kept")
    ap.add_argument("--loads", default="0,1,2", help="competing processes per measurement")
    ap.add_argument("extra", nargs="*", help="extra train options (after --)")
    args = ap.parse_args()
    loads = [int(x) for x in args.loads.split(",")]
    table: dict[str, dict[int, dict[str, float]]] = {m: {} for m in MODES}
    for load in loads:
        for _ in range(args.repeat):
            for name, mode in MODES.items():
                r = run_job(mode, load, args.steps, args.extra)
                best = table[name].get(load)
                if best is None or r["sps"] > best["sps"]:
                    table[name][load] = r
                print(f"{name:6s} ({mode}) beside {load}: {r['sps']:.0f} steps/s, "
                      f"{r['threads_at_end']} threads at the end", flush=True)
    print()
    print("| competing processes | before: steps/s (of quiet) | after: steps/s (of quiet) "
          "| after / before | goal |")
    print("|---|---|---|---|---|")
    result: dict[str, object] = {"machine": f"{platform.machine()} {os.cpu_count()} cores",
                                 "steps": args.steps, "repeat": args.repeat, "rows": []}
    quiet = {m: table[m].get(0, {}).get("sps") for m in MODES}
    for load in loads:
        b, a = table["before"][load]["sps"], table["after"][load]["sps"]
        fb = b / quiet["before"] if quiet["before"] else float("nan")
        fa = a / quiet["after"] if quiet["after"] else float("nan")
        goal = GOALS.get(load)
        verdict = "" if goal is None else f">= {goal:.0%}: {'met' if fa >= goal else 'NOT met'}"
        if load == 0 and quiet["before"]:
            verdict = f"quiet unchanged: {a / b:.2f}x"
        print(f"| {load} | {b:.1f} ({fb:.0%}) | {a:.1f} ({fa:.0%}) | {a / b:.2f}x | {verdict} |")
        result["rows"].append({"load": load, "before_sps": b, "after_sps": a,
                               "before_of_quiet": round(fb, 3), "after_of_quiet": round(fa, 3),
                               "after_threads": table["after"][load]["threads_at_end"]})
    print(json.dumps(result))


if __name__ == "__main__":
    main()
