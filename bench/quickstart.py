"""The README's main job, timed: ``vlmagent train --env fetch`` with every default.

Runs the real command in a subprocess (a temp output folder) and reports its end-to-end
wall time and the trainer's env steps/s (``sps`` of the last metrics line: steps over
training time, model loading excluded), each as a ratio to its target (issue 6: at least
50 steps/s on 2 CPU cores; the quickstart under 5 minutes). Run:
``python bench/quickstart.py [--env fetch] [extra train options...]``; the last line is
one JSON object.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGET_SPS = 50.0
TARGET_SECONDS = 300.0


def main() -> None:
    extra = sys.argv[1:]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "vlmagent", "train", "--env", "fetch", "--out", str(out),
               "--json", *extra]
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if res.returncode != 0:
            sys.exit(f"train failed: {res.stderr.strip().splitlines()[-1:]}")
        lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    last = lines[-1]
    result = {
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "command": "vlmagent train --env fetch " + " ".join(extra),
        "total_steps": last["global_step"],
        "steps_per_s": last["sps"],
        "steps_per_s_vs_target": round(last["sps"] / TARGET_SPS, 2),
        "wall_s": round(wall, 1),
        "wall_vs_target": round(wall / TARGET_SECONDS, 2),
        "final_mean_return": last["mean_return"],
    }
    print(f"{result['total_steps']} steps at {last['sps']} steps/s, {wall:.0f} s end to end")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
