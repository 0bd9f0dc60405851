"""Does PPO improve the VLM? Train VLM-PPO per env and seed, then compare the final policy
with the zero-shot policy on the same held-out episodes (paired).

For each env and seed: ``vlmagent train`` (the default preset unless ``--set`` changes it)
from the bundled model, then the final policy and the zero-shot policy (the same model with
the adapters disabled) play the same ``--episodes`` evaluation episodes (env seeds and
sampling noise shared). Printed per env: zero-shot and final mean return, the pooled paired
improvement with its t and 95% interval, training wall-clock seconds and env steps/s.
The last line is one JSON object.

    python bench/learning.py                                   # all three envs, 3 seeds
    python bench/learning.py --env fetch --seeds 1 --total-steps 4096
    python bench/learning.py --env frozenlake --set update_epochs=2 --set lr=3e-4

``--set NAME=VALUE`` overrides a PPO setting (a ``PPOConfig`` field) or a VLM setting (a
``VLMConfig`` field); runs are kept under ``--out`` (default: a temporary folder).

Learning curves: ``--budgets 8192,32768,65536,131072`` trains ONE run per env and seed to
the largest budget, checkpointing on the way, and evaluates the checkpoint at each budget
(the first at or past it) against zero-shot on the same ``--episodes`` episodes; the
CPU-minutes of a budget are the run's training time at that checkpoint (``elapsed_s`` of
its metrics line). Each env's curve goes to ``OUT/ENV/curve.json``; ``--plot OUT [OUT
...] --figure FILE`` draws the improvement (95% interval) against env steps and against
CPU-minutes, one panel per env, one line per OUT (setting):

    python bench/learning.py --env frozenlake --budgets 8192,32768,65536,131072 \
        --threads 1 --out runs/curves/default
    python bench/learning.py --plot runs/curves/default runs/curves/grpo --figure docs/curves.png

``--pair A B`` compares two settings' curves on the same evaluation episodes (each
checkpoint's per-episode returns are in ``curve.json``): A minus B at each env and budget,
paired, pooled over seeds.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ENVS = ("frozenlake", "fetch", "gotoredballgrey")


def split_settings(pairs: list[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``NAME=VALUE`` pairs -> (PPO overrides, VLM options), each cast to its field's type."""
    from vlmagent.agents.vlm import VLMConfig
    from vlmagent.errors import VlmAgentError
    from vlmagent.ppo.config import PPOConfig
    from vlmagent.settings import assignments

    try:
        ppo, vlm = assignments(pairs, PPOConfig, VLMConfig)
    except VlmAgentError as err:
        sys.exit(str(err))
    return ppo, vlm


def env_options(args: argparse.Namespace) -> dict[str, Any]:
    """The env options of ``--actions`` (none: each env's default action set)."""
    return {} if args.actions is None else {"actions": args.actions}


def run_env(env: str, seeds: list[int], args: argparse.Namespace, ppo: dict[str, Any],
            vlm: dict[str, Any], out: Path) -> dict[str, Any]:
    from vlmagent import runs
    from vlmagent.heldout import final_vs_start
    from vlmagent.rundir import RESULT, RunDir
    from vlmagent.stats import paired_diff

    finals: list[float] = []
    starts: list[float] = []
    per_seed = []
    train_s = 0.0
    steps = 0
    for seed in seeds:
        overrides = {**ppo, "seed": seed}
        if args.total_steps:
            overrides["total_steps"] = args.total_steps
        config = runs.ppo_config("vlm", "default", overrides)
        run_dir = out / env / f"seed{seed}"
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):  # BabyAI's "Sampling rejected"
            runs.start_training("vlm", env, config, run_dir, env_options=env_options(args),
                                agent_options=runs.agent_options("vlm", "default", vlm))
        train_s += time.perf_counter() - t0
        lines = RunDir(run_dir).metrics.read_text().splitlines()
        steps += json.loads(lines[-1])["global_step"]
        agent, _ = runs.load_for_eval(RunDir(run_dir).final)
        t1 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            held = final_vs_start(agent, env, episodes=args.episodes, seed=seed,
                                      env_options=env_options(args))
        # Result files that `vlmagent compare OUT` pairs into the findings (Q3 here).
        from vlmagent.fileio import write_json_atomic

        model = runs.agent_model(agent)
        write_json_atomic(out / env / f"eval-seed{seed}" / RESULT, runs.result_row(
            "eval", env, "vlm", model, seed, False, held.final,
            checkpoint=str(RunDir(run_dir).final.resolve()), global_step=config.total_steps))
        write_json_atomic(out / env / f"zeroshot-seed{seed}" / RESULT, runs.result_row(
            "zeroshot", env, "vlm", model, seed, False, held.baseline))
        finals += held.final.returns
        starts += held.baseline.returns
        per_seed.append({"seed": seed, "final": held.final.mean_return,
                         "zeroshot": held.baseline.mean_return,
                         "diff": held.diff.mean_diff, "t": held.diff.t,
                         "eval_s": round(time.perf_counter() - t1, 1)})
        print(f"  {env} seed {seed}: final {held.final.mean_return:.3f} vs zero-shot "
              f"{held.baseline.mean_return:.3f} ({held.diff.mean_diff:+.3f}, t "
              f"{held.diff.t:.2f}); train {time.perf_counter() - t0:.0f} s", flush=True)
    d = paired_diff(finals, starts)
    return {
        "env": env,
        "zeroshot": d.mean_b,
        "final": d.mean_a,
        "improvement": d.mean_diff,
        "stderr": d.stderr,
        "t": d.t,
        "ci95": list(d.ci95),
        "n": d.n,
        "train_s_per_run": round(train_s / len(seeds), 1),
        "steps_per_run": steps // len(seeds),
        "steps_per_s": round(steps / train_s, 1),
        "seeds": per_seed,
    }


def run_curve(env: str, seeds: list[int], budgets: list[int], args: argparse.Namespace,
              ppo: dict[str, Any], vlm: dict[str, Any], out: Path) -> dict[str, Any]:
    """One run per seed to ``max(budgets)``, each budget's checkpoint against zero-shot."""
    import math

    from vlmagent import runs
    from vlmagent.fileio import write_json_atomic
    from vlmagent.heldout import final_vs_start
    from vlmagent.rundir import RunDir
    from vlmagent.stats import paired_diff

    every = math.gcd(*budgets)
    pooled: dict[int, tuple[list[float], list[float]]] = {b: ([], []) for b in budgets}
    minutes: dict[int, list[float]] = {b: [] for b in budgets}
    at_step: dict[int, list[int]] = {b: [] for b in budgets}
    per_seed: dict[int, list[dict[str, Any]]] = {b: [] for b in budgets}
    for seed in seeds:
        overrides = {**ppo, "seed": seed, "total_steps": max(budgets),
                     "checkpoint_every": every, "final_eval_episodes": 0}
        config = runs.ppo_config("vlm", "default", overrides)
        run_dir = out / env / f"seed{seed}"
        run = RunDir(run_dir)
        if not run.final.is_dir():
            with contextlib.redirect_stdout(io.StringIO()):  # BabyAI's "Sampling rejected"
                if run.is_run:
                    runs.continue_training(run_dir)
                else:
                    runs.start_training("vlm", env, config, run_dir, env_options=env_options(args),
                                        agent_options=runs.agent_options("vlm", "default", vlm))
        lines = [json.loads(x) for x in run.metrics.read_text().splitlines()]
        elapsed, offset, last = {}, 0.0, 0.0
        for m in lines:  # elapsed_s restarts at a resume: add the earlier calls' time
            now = float(m.get("elapsed_s") or 0.0)
            if now < last:
                offset += last
            last = now
            elapsed[m["global_step"]] = offset + now
        ckpts = sorted([(int(p.name.split("-")[1]), p) for p in run.steps()])
        ckpts.append((lines[-1]["global_step"], run.final))
        for b in budgets:
            step, path = next((s_, p) for s_, p in ckpts if s_ >= b)
            agent, _ = runs.load_for_eval(path)
            with contextlib.redirect_stdout(io.StringIO()):
                held = final_vs_start(agent, env, episodes=args.episodes, seed=seed,
                                      env_options=env_options(args))
            pooled[b][0].extend(held.final.returns)
            pooled[b][1].extend(held.baseline.returns)
            minutes[b].append(elapsed.get(step, float("nan")) / 60)
            at_step[b].append(step)
            per_seed[b].append({"seed": seed, "step": step, "cpu_minutes": minutes[b][-1],
                                "mean_a": held.final.mean_return,
                                "mean_b": held.baseline.mean_return,
                                "mean_diff": held.diff.mean_diff, "t": held.diff.t,
                                "returns": [float(r) for r in held.final.returns]})
            print(f"  {env} seed {seed} at {step} steps ({minutes[b][-1]:.1f} min): "
                  f"{held.final.mean_return:.3f} vs zero-shot {held.baseline.mean_return:.3f} "
                  f"({held.diff.mean_diff:+.3f}, t {held.diff.t:.2f})", flush=True)
            del agent
    points = []
    for b in budgets:
        d = paired_diff(*pooled[b])
        points.append({"budget": b, "steps": float(np.mean(at_step[b])),
                       "cpu_minutes": float(np.mean(minutes[b])), **d.to_dict(),
                       "per_seed": per_seed[b]})
    curve = {"env": env, "seeds": seeds, "episodes": args.episodes, "settings": args.set,
             "points": points}
    write_json_atomic(out / env / "curve.json", curve)
    return curve


def plot(outs: list[Path], figure: Path) -> None:
    """The curves of ``outs`` (folders of ``ENV/curve.json``): improvement over zero-shot
    with its 95% interval, against env steps (top) and CPU-minutes (bottom)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = {o: {c.parent.name: json.loads(c.read_text()) for c in sorted(o.glob("*/curve.json"))}
              for o in outs}
    envs = sorted({e for c in curves.values() for e in c})
    fig, axes = plt.subplots(2, len(envs), figsize=(4.2 * len(envs), 6.4), squeeze=False)
    for col, env in enumerate(envs):
        for k, o in enumerate(outs):  # one colour per folder, the same in every panel
            if env not in curves[o]:
                continue
            pts = curves[o][env]["points"]
            seeds = len(curves[o][env]["seeds"])
            label = f"{o.name} ({seeds} seed{'s' * (seeds > 1)})"
            y = np.array([p["mean_diff"] for p in pts])
            lo = y - np.array([p["ci95"][0] for p in pts])
            hi = np.array([p["ci95"][1] for p in pts]) - y
            for row, key in enumerate(("steps", "cpu_minutes")):
                x = [p[key] for p in pts]
                axes[row][col].errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3,
                                        color=f"C{k}", label=label)
        for row, xlabel in enumerate(("env steps", "CPU-minutes of training")):
            ax = axes[row][col]
            ax.axhline(0, color="grey", lw=0.8)
            ax.axhline(0.10, color="grey", lw=0.8, ls=":")
            ax.set_xlabel(xlabel)
            if row == 0:
                ax.set_xscale("log", base=2)
            ax.set_ylabel("return - zero-shot (95% CI)")
            ax.set_title(env)
            ax.legend(fontsize=7)
    fig.tight_layout()
    figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(figure, dpi=110)
    print(f"wrote {figure}")


def pair(a: Path, b: Path) -> list[dict[str, Any]]:
    """Two settings' curves (``--out`` folders) against each other: at each env and budget
    both have, A's returns minus B's on the same evaluation episodes (each seed's), pooled
    over the seeds both have, and each seed's own mean difference."""
    from vlmagent.stats import paired_diff

    rows = []
    for ca in sorted(a.glob("*/curve.json")):
        cb = b / ca.parent.name / "curve.json"
        if not cb.is_file():
            continue
        pa, pb = json.loads(ca.read_text()), json.loads(cb.read_text())
        for x in pa["points"]:
            y = next((q for q in pb["points"] if q["budget"] == x["budget"]), None)
            if y is None:
                continue
            ra, rb, each = [], [], {}
            seeds = {s["seed"]: s for s in y["per_seed"]}
            for s in x["per_seed"]:
                if s["seed"] in seeds and "returns" in s and "returns" in seeds[s["seed"]]:
                    ra += s["returns"]
                    rb += seeds[s["seed"]]["returns"]
                    each[s["seed"]] = float(np.mean(s["returns"])
                                            - np.mean(seeds[s["seed"]]["returns"]))
            if not ra:
                continue
            d = paired_diff(ra, rb)
            rows.append({"env": ca.parent.name, "budget": x["budget"], **d.to_dict(),
                         "per_seed": each})
            print(f"{ca.parent.name} at {x['budget']} steps: {a.name} {d.mean_a:.3f}, {b.name} "
                  f"{d.mean_b:.3f}, A - B {d.mean_diff:+.3f} (t {d.t:.2f}, 95% CI "
                  f"[{d.ci95[0]:+.3f}, {d.ci95[1]:+.3f}], n {d.n}; each seed "
                  + ", ".join(f"{k} {v:+.3f}" for k, v in each.items()) + ")", flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", action="append", choices=ENVS, help="env (repeatable)")
    parser.add_argument("--seeds", default="1,2,3", help="comma-separated training seeds")
    parser.add_argument("--actions", default=None, help="MiniGrid envs: macro (default) or "
                        "native")
    parser.add_argument("--episodes", type=int, default=100, help="eval episodes per seed")
    parser.add_argument("--total-steps", type=int, default=0, help="0: the preset's")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--out", type=Path, default=None, help="keep runs here")
    parser.add_argument("--budgets", default="", help="comma-separated env-step budgets: "
                        "evaluate one run per seed at each (a learning curve)")
    parser.add_argument("--plot", type=Path, nargs="+", help="draw the curves of these --out "
                        "folders (no training)")
    parser.add_argument("--figure", type=Path, default=Path("curves.png"))
    parser.add_argument("--pair", type=Path, nargs=2, metavar=("A", "B"),
                        help="two --out folders' curves against each other, paired on the "
                             "same evaluation episodes (no training)")
    args = parser.parse_args()
    if args.plot:
        plot(args.plot, args.figure)
        return
    if args.pair:
        print(json.dumps({"a": str(args.pair[0]), "b": str(args.pair[1]),
                          "rows": pair(*args.pair)}))
        return
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    ppo, vlm = split_settings(args.set)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        rows = []
        budgets = sorted(int(b) for b in args.budgets.split(",") if b.strip())
        for env in args.env or ENVS:
            if budgets:
                curve = run_curve(env, seeds, budgets, args, ppo, vlm, out)
                rows.append(curve)
                for p in curve["points"]:
                    print(f"{env} at {p['steps']:.0f} steps ({p['cpu_minutes']:.1f} min): "
                          f"{p['mean_diff']:+.3f} (t {p['t']:.2f}, 95% CI [{p['ci95'][0]:+.3f}, "
                          f"{p['ci95'][1]:+.3f}], n {p['n']})", flush=True)
                continue
            row = run_env(env, seeds, args, ppo, vlm, out)
            rows.append(row)
            print(f"{env}: zero-shot {row['zeroshot']:.3f} -> final {row['final']:.3f}, "
                  f"{row['improvement']:+.3f} (t {row['t']:.2f}, 95% CI "
                  f"[{row['ci95'][0]:+.3f}, {row['ci95'][1]:+.3f}], n {row['n']}); "
                  f"{row['train_s_per_run']:.0f} s and {row['steps_per_run']} steps per run, "
                  f"{row['steps_per_s']} steps/s", flush=True)
    print(json.dumps({
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "threads": torch.get_num_threads(),
        "settings": args.set,
        "episodes": args.episodes,
        "envs": rows,
    }))


if __name__ == "__main__":
    main()
