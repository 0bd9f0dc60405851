"""The README's main job, timed: ``vlmagent train --env fetch`` with every default.

Runs the real command in a subprocess (a temp output folder) and reports its end-to-end
wall time and the trainer's env steps/s (``sps`` of the last metrics line: steps over
training time, model loading excluded), each as a ratio to its target (issue 6: at least
50 steps/s on 2 CPU cores; the quickstart under 5 minutes).

``--against REV`` also runs the main job of another version of vlmagent (a git revision
of this checkout, unpacked into a temp folder and run from there with its own bundled
model and defaults, in the same Python environment), alternating the two ``--repeat``
times, and prints the speed ratio: how issue 20's "2x the main job's steps/s" is
measured, since machines differ about 2x.

Run: ``python bench/quickstart.py [--against REV] [--repeat N] [--steps N] [-- extra train
options...]``; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

TARGET_SPS = 50.0
TARGET_SECONDS = 300.0
ROOT = Path(__file__).resolve().parent.parent


def run_main_job(source: Path, steps: int | None, extra: list[str]) -> dict:
    from vlmagent.rundir import RunDir

    """``vlmagent train --env fetch`` of the package in ``source``; its figures."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "vlmagent", "train", "--env", "fetch", "--out", str(out),
               "--json", *(["--total-steps", str(steps)] if steps else []), *extra]
        env = {**os.environ, "PYTHONPATH": str(source), "HF_HUB_OFFLINE": "1",
               # A fresh zero-shot cache: each version evaluates its own model.
               "VLMAGENT_CACHE_DIR": str(Path(tmp) / "cache")}
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp, env=env)
        wall = time.perf_counter() - t0
        if res.returncode != 0:
            sys.exit(f"train failed ({source}): {res.stderr.strip().splitlines()[-1:]}")
        lines = [json.loads(x) for x in RunDir(out).metrics.read_text().splitlines()]
    last = lines[-1]
    return {"total_steps": last["global_step"], "steps_per_s": last["sps"],
            "wall_s": round(wall, 1), "final_mean_return": last["mean_return"]}


def unpack(rev: str, into: Path) -> Path:
    """The tree of git revision ``rev`` of this checkout, unpacked under ``into``."""
    archive = into / "tree.tar"
    subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", "-o", str(archive), rev],
                   check=True)
    dest = into / "tree"
    with tarfile.open(archive) as tar:
        tar.extractall(dest, filter="data")
    return dest


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", help="a git revision to run side by side")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each version (best kept)")
    ap.add_argument("--steps", type=int, default=None, help="--total-steps (default: the "
                    "main job's own)")
    ap.add_argument("extra", nargs="*", help="extra train options (after --)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        versions = {"this": ROOT}
        if args.against:
            versions[args.against] = unpack(args.against, Path(tmp))
        best: dict[str, dict] = {}
        for r in range(args.repeat):
            for name, source in versions.items():
                got = run_main_job(source, args.steps, args.extra)
                print(f"run {r + 1}, {name}: {got['total_steps']} steps at "
                      f"{got['steps_per_s']} steps/s, {got['wall_s']:.0f} s end to end",
                      flush=True)
                if name not in best or got["steps_per_s"] > best[name]["steps_per_s"]:
                    best[name] = got
    this = best["this"]
    result = {
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "command": "vlmagent train --env fetch " + " ".join(args.extra),
        **this,
        "steps_per_s_vs_target": round(this["steps_per_s"] / TARGET_SPS, 2),
        "wall_vs_target": round(this["wall_s"] / TARGET_SECONDS, 2),
    }
    if args.against:
        other = best[args.against]
        result["against"] = {"rev": args.against, **other,
                             "speedup": round(this["steps_per_s"] / other["steps_per_s"], 2)}
        print(f"this version {this['steps_per_s']} steps/s, {args.against} "
              f"{other['steps_per_s']} steps/s: {result['against']['speedup']}x")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
