"""Does VLM-PPO learn where its prior is wrong? VLM-PPO and CNN-PPO, same trainer, same steps.

Runs the paper's grid (:func:`vlmagent.grid.run_grid`: agents ``vlm``, ``cnn``,
``zeroshot``, ``random``, seeds 1..N, the default presets) to ``--total-steps`` with a
checkpoint every ``gcd(--budgets)`` steps, then evaluates every train run's checkpoint at
each budget (the first at or past it) on the same ``--episodes`` evaluation episodes as
the zero-shot and random cells of its seed (env seeds and sampling noise shared): the
VLM's and the CNN's curves are paired with each other and with zero-shot, episode by
episode. The grid's folder is ``vlmagent compare``'s too (Figure 2 reads the same runs);
what a budget's evaluation found is kept under ``OUT/ENV/curves/`` (files that compare
does not read), so an interrupted bench continues where it stopped, runs included.

    python bench/learnability.py --env fetch --env gotoredballgrey --actions native \\
        --seeds 3 --total-steps 131072 --budgets 8192,32768,65536,131072 --out runs/grid/native
    python bench/learnability.py --env frozenlake --env fetch --env gotoredballgrey \\
        --seeds 3 --total-steps 131072 --budgets 4096,16384,65536,131072 --out runs/grid/macro
    python bench/learnability.py --plot runs/grid/native runs/grid/macro \\
        --figure docs/learnability.png

Printed per env and budget: each agent's mean return over seeds (± std), VLM-PPO minus
CNN-PPO and VLM-PPO minus zero-shot, paired over every seed's episodes (with t and the
95% interval), and each seed's own difference. ``OUT/ENV/learnability.json`` holds it all;
the last line is one JSON object. Two of these on one ``--out`` share its cells: a run
another process is training is left to it (its folder's lock), so each core can take a
seed (``OMP_NUM_THREADS=1 ... --threads 1`` each).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

TRAINED = ("vlm", "cnn")
LABELS = {"vlm": "VLM-PPO", "cnn": "CNN-PPO", "zeroshot": "VLM zero-shot", "random": "random"}


def env_label(env: str, env_options: dict[str, Any]) -> str:
    actions = env_options.get("actions")
    return f"{env} ({actions} actions)" if actions else env


def _returns(path: Path) -> list[float]:
    return [float(r) for r in json.loads(path.read_text())["returns"]]


def budget_returns(cell: Any, budget: int, episodes: int, env_options: dict[str, Any]
                   ) -> tuple[int, list[float]]:
    """(global step, returns) of ``cell``'s checkpoint at ``budget`` on its seed's
    evaluation episodes, evaluated once and kept under ``ENV/curves/``."""
    from vlmagent import runs
    from vlmagent.evaluate import evaluate
    from vlmagent.fileio import write_json_atomic
    from vlmagent.rundir import RunDir

    run = RunDir(cell.path)
    lines = [json.loads(x) for x in run.metrics.read_text().splitlines() if x.strip()]
    curves = cell.path.parent / "curves" / f"{cell.agent}-seed{cell.seed}"
    ckpts = {int(p.name.split("-")[1]): p for p in run.steps()}
    ckpts[int(lines[-1]["global_step"])] = run.final
    # Evaluations already kept count as checkpoints: a committed copy of the grid
    # (docs/results) has them but not the checkpoints they were played from.
    for played in curves.glob("step-*.json"):
        ckpts.setdefault(int(played.stem.split("-")[1]), played)
    step, path = min(((s, p) for s, p in ckpts.items() if s >= budget), key=lambda sp: sp[0])
    kept = curves / f"step-{step}.json"
    if kept.is_file():
        return step, _returns(kept)
    elapsed = _elapsed_minutes(lines).get(step, float("nan"))
    final = cell.eval_path / "result.json"  # the grid's evaluation of the final policy:
    if path == run.final and final.is_file():  # the same episodes, already played
        done = json.loads(final.read_text())
        if done.get("global_step") == step and len(done.get("returns", ())) == episodes:
            write_json_atomic(kept, {**done, "budget": budget, "train_minutes": elapsed})
            return step, _returns(kept)
    agent, _ = runs.load_for_eval(path)
    with contextlib.redirect_stdout(io.StringIO()):  # BabyAI's "Sampling rejected"
        stats = evaluate(agent, cell.env, episodes=episodes, seed=cell.seed,
                         env_options=env_options)
    write_json_atomic(kept, {"env": cell.env, "env_options": env_options, "agent": cell.agent,
                             "seed": cell.seed, "global_step": step, "budget": budget,
                             "train_minutes": elapsed, **stats.to_dict()})
    return step, stats.returns


def _elapsed_minutes(lines: list[dict[str, Any]]) -> dict[int, float]:
    """Training minutes at each metrics line (``elapsed_s`` restarts at a resume)."""
    out, offset, last = {}, 0.0, 0.0
    for m in lines:
        now = float(m.get("elapsed_s") or 0.0)
        if now < last:
            offset += last
        last = now
        out[int(m["global_step"])] = (offset + now) / 60
    return out


def measure(env: str, out: Path, seeds: int, budgets: list[int], episodes: int,
            env_options: dict[str, Any]) -> dict[str, Any]:
    """Every budget's evaluation of env ``env``'s grid runs, paired."""
    from vlmagent.grid import plan
    from vlmagent.stats import paired_diff

    cells = {(c.agent, c.seed): c for c in plan(out, [env], list(LABELS), seeds)}
    fixed = {a: {s: _returns(cells[(a, s)].path / "result.json") for s in range(1, seeds + 1)}
             for a in ("zeroshot", "random")}
    points = []
    for budget in budgets:
        point: dict[str, Any] = {"budget": budget}
        got = {}
        for agent in TRAINED:
            per_seed = {s: budget_returns(cells[(agent, s)], budget, episodes, env_options)
                        for s in range(1, seeds + 1)}
            got[agent] = {s: r for s, (_, r) in per_seed.items()}
            means = [float(np.mean(r)) for r in got[agent].values()]
            point[agent] = {"steps": [st for st, _ in per_seed.values()], "seed_means": means,
                            "mean": float(np.mean(means)), "std": float(np.std(means))}
        for name, a, b in (("vlm_minus_cnn", got["vlm"], got["cnn"]),
                           ("vlm_minus_zeroshot", got["vlm"], fixed["zeroshot"]),
                           ("cnn_minus_random", got["cnn"], fixed["random"])):
            pooled = paired_diff([x for s in a for x in a[s]], [x for s in b for x in b[s]])
            point[name] = {**pooled.to_dict(),
                           "seeds": [paired_diff(a[s], b[s]).mean_diff for s in sorted(a)]}
        points.append(point)
    levels = {a: {"seed_means": [float(np.mean(fixed[a][s])) for s in sorted(fixed[a])]}
              for a in fixed}
    for lv in levels.values():
        lv["mean"], lv["std"] = float(np.mean(lv["seed_means"])), float(np.std(lv["seed_means"]))
    return {"env": env, "env_options": env_options, "label": env_label(env, env_options),
            "seeds": seeds, "episodes": episodes, "points": points, "levels": levels,
            "folder": str(cells[("vlm", 1)].path.parent)}


def against(env: str, out: Path, base: Path, seeds: int, budgets: list[int], episodes: int,
            env_options: dict[str, Any]) -> dict[str, Any]:
    """VLM-PPO of grid ``out`` minus VLM-PPO of grid ``base`` (another setting, the same
    cells otherwise) at every budget, paired: a cell's evaluation episodes are its seed's
    in both folders."""
    from vlmagent.grid import plan
    from vlmagent.stats import paired_diff

    ours, theirs = (plan(folder, [env], ["vlm"], seeds) for folder in (out, base))
    points = []
    for budget in budgets:
        a = {c.seed: budget_returns(c, budget, episodes, env_options)[1] for c in ours}
        b = {c.seed: budget_returns(c, budget, episodes, env_options)[1] for c in theirs}
        pooled = paired_diff([x for s in sorted(a) for x in a[s]],
                             [x for s in sorted(b) for x in b[s]])
        points.append({"budget": budget, **pooled.to_dict(),
                       "seeds": [paired_diff(a[s], b[s]).mean_diff for s in sorted(a)]})
    return {"env": env, "env_options": env_options, "out": str(out), "base": str(base),
            "seeds": seeds, "episodes": episodes, "points": points,
            "folder": str(ours[0].path.parent)}


def report_against(cmp: dict[str, Any]) -> None:
    print(f"{env_label(cmp['env'], cmp['env_options'])}: VLM-PPO of {cmp['out']} minus VLM-PPO "
          f"of {cmp['base']} ({cmp['seeds']} seeds x {cmp['episodes']} paired episodes)")
    for p in cmp["points"]:
        print(f"  {p['budget']:>7} steps: {p['mean_a']:.3f} vs {p['mean_b']:.3f}, "
              f"{p['mean_diff']:+.3f} (t {p['t']:.1f}); per seed "
              + ", ".join(f"{d:+.3f}" for d in p["seeds"]), flush=True)


def report(curve: dict[str, Any]) -> None:
    lv = curve["levels"]
    print(f"{curve['label']}: zero-shot {lv['zeroshot']['mean']:.3f}, random "
          f"{lv['random']['mean']:.3f} ({curve['seeds']} seeds x {curve['episodes']} episodes)")
    for p in curve["points"]:
        vc, vz = p["vlm_minus_cnn"], p["vlm_minus_zeroshot"]
        print(f"  {p['budget']:>7} steps: VLM-PPO {p['vlm']['mean']:.3f} ± {p['vlm']['std']:.3f}"
              f", CNN-PPO {p['cnn']['mean']:.3f} ± {p['cnn']['std']:.3f}; VLM - CNN "
              f"{vc['mean_diff']:+.3f} (t {vc['t']:.1f}), VLM - zero-shot {vz['mean_diff']:+.3f} "
              f"(t {vz['t']:.1f}); per seed VLM - zero-shot "
              + ", ".join(f"{d:+.3f}" for d in vz["seeds"]), flush=True)


def _macro_panel(ax: Any, curve: dict[str, Any]) -> None:
    """A ``bench/learning.py --budgets`` curve (VLM-PPO against zero-shot only, pooled over
    its seeds): the trained policy's return with the 95% interval of its paired
    improvement, zero-shot as a line."""
    pts = curve["points"]
    x = [p["budget"] for p in pts]
    y = np.array([p["mean_a"] for p in pts])
    zs = float(np.mean([p["mean_b"] for p in pts]))  # the same episodes at every budget
    lo = np.array([p["ci95"][0] for p in pts])
    hi = np.array([p["ci95"][1] for p in pts])
    diff = np.array([p["mean_diff"] for p in pts])
    ax.errorbar(x, y, yerr=[diff - lo, hi - diff], marker="o", color="C0", capsize=3,
                label=f"{LABELS['vlm']} (95% interval of the paired gain)")
    ax.axhline(zs, color="C2", ls="--", lw=1, label=LABELS["zeroshot"])
    ax.set_title(f"{curve['env']} (macro actions; CNN-PPO not run)", fontsize=10)
    ax.set_ylabel(f"return ({len(curve['seeds'])} seeds x {curve['episodes']} episodes)")


def _grid_panel(ax: Any, curve: dict[str, Any]) -> None:
    """A learnability curve: each trained agent's mean return over seeds (± 1 std),
    zero-shot and random as bands."""
    x = [p["budget"] for p in curve["points"]]
    for k, agent in enumerate(TRAINED):
        y = np.array([p[agent]["mean"] for p in curve["points"]])
        sd = np.array([p[agent]["std"] for p in curve["points"]])
        ax.plot(x, y, marker="o", color=f"C{k}", label=LABELS[agent])
        ax.fill_between(x, y - sd, y + sd, color=f"C{k}", alpha=0.2)
    for k, level in enumerate(("zeroshot", "random")):
        lv = curve["levels"][level]
        ax.axhline(lv["mean"], color=f"C{k + 2}", ls="--", lw=1, label=LABELS[level])
        ax.axhspan(lv["mean"] - lv["std"], lv["mean"] + lv["std"], color=f"C{k + 2}",
                   alpha=0.1)
    ax.set_title(curve["label"], fontsize=10)
    ax.set_ylabel(f"return ({curve['seeds']} seeds x {curve['episodes']} episodes)")


def plot(outs: list[Path], figure: Path) -> None:
    """One panel per env of ``outs``: this bench's curves (``ENV/learnability.json``) and
    ``bench/learning.py --budgets`` curves (``ENV/curve.json``, the macro envs' VLM-PPO)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = []
    for o in outs:
        for p in sorted(o.glob("*/learnability.json")):
            curve = json.loads(p.read_text())
            if len(outs) > 1:  # which grid (setting) a panel is from
                curve["label"] = f"{curve['label']}\nfrom {o.as_posix()}"
            panels.append((_grid_panel, curve))
    panels += [(_macro_panel, json.loads(p.read_text()))
               for o in outs for p in sorted(o.glob("*/curve.json"))]
    if not panels:
        sys.exit(f"no learnability.json or curve.json under {', '.join(map(str, outs))}")
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols, 3.4 * rows), squeeze=False)
    for ax, (draw, curve) in zip(axes.flat, panels, strict=False):
        draw(ax, curve)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("env steps")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(panels):]:
        ax.set_visible(False)
    fig.tight_layout()
    figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(figure, dpi=110)
    print(f"wrote {figure}")


def train_cells(args: argparse.Namespace, envs: list[str], agents: list[str],
                budgets: list[int], ppo_options: dict[str, Any], vlm_options: dict[str, Any],
                env_options: dict[str, Any]) -> bool:
    """Run what is missing of the grid (``--agents``' cells), a checkpoint every
    ``gcd(budgets)`` steps; True when all four agents' cells are there for the paired
    report, False (after printing the budget returns it has) when some are not."""
    from vlmagent.grid import plan, run_grid

    every = math.gcd(*budgets)
    with contextlib.redirect_stdout(io.StringIO()):  # BabyAI's "Sampling rejected"
        done = run_grid(args.out, envs, agents, args.seeds, total_steps=args.total_steps,
                        episodes=args.episodes, model=args.model, env_options=env_options,
                        ppo_overrides={**ppo_options, "checkpoint_every": every,
                                       "final_eval_episodes": 0},
                        vlm_options=vlm_options)
    if done.interrupted is not None:
        sys.exit(f"interrupted: {done.interrupted.message}")
    busy = {(c.env, c.agent, c.seed) for c in done.busy}
    for env, agent, seed in sorted(busy):
        print(f"{env} {agent} seed {seed}: being trained by another process, left to it")
    if set(agents) != set(LABELS) or busy:
        cells = []
        trained = [a for a in agents if a in TRAINED]  # none: only fixed agents were run
        for cell in plan(args.out, envs, trained, args.seeds) if trained else []:
            if (cell.env, cell.agent, cell.seed) in busy:
                continue
            for budget in budgets:
                step, returns = budget_returns(cell, budget, args.episodes, env_options)
                print(f"{cell.env} {cell.agent} seed {cell.seed} at {step} steps: "
                      f"{np.mean(returns):.3f}", flush=True)
                cells.append({"env": cell.env, "agent": cell.agent, "seed": cell.seed,
                              "budget": budget, "global_step": step,
                              "mean_return": float(np.mean(returns))})
        print(f"ran {', '.join(agents)} only: run again without --agents for the paired report"
              if not busy else "run again when the other process is done for the paired report")
        print(json.dumps({"agents": agents, "cells": cells,
                          "busy": [list(b) for b in sorted(busy)]}))
        return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", action="append", help="env (repeatable)")
    parser.add_argument("--actions", default=None, help="MiniGrid envs: macro or native")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--total-steps", type=int, default=131072)
    parser.add_argument("--budgets", default="8192,32768,65536,131072")
    parser.add_argument("--episodes", type=int, default=100, help="eval episodes per seed")
    parser.add_argument("--model", default=None, help="the VLM (default: the bundled model)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="a VLMConfig field for the VLM cells (e.g. policy_head=true) or "
                             "a PPOConfig field for both trained agents (anneal_lr=true)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--agents", default=",".join(LABELS),
                        help="run only these agents' cells now (e.g. cnn,random: they do not "
                             "depend on the VLM); the paired report needs all four")
    parser.add_argument("--out", type=Path, default=Path("runs/grid/learnability"))
    parser.add_argument("--against", type=Path, default=None, metavar="BASE",
                        help="only compare: VLM-PPO of --out minus VLM-PPO of grid BASE (the "
                             "same cells with another setting), paired, at every budget")
    parser.add_argument("--report", action="store_true", help="no training: the paired "
                        "report of what --out holds (a committed copy in docs/results, say)")
    parser.add_argument("--plot", type=Path, nargs="+", help="draw these --out folders")
    parser.add_argument("--figure", type=Path, default=Path("learnability.png"))
    args = parser.parse_args()
    if args.plot:
        plot(args.plot, args.figure)
        return
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    from vlmagent.agents.config import VLMConfig
    from vlmagent.errors import VlmAgentError
    from vlmagent.fileio import write_json_atomic
    from vlmagent.ppo.config import PPOConfig
    from vlmagent.settings import assignments

    if args.threads:
        torch.set_num_threads(args.threads)
    budgets = sorted(int(b) for b in args.budgets.split(",") if b.strip())
    if not budgets or budgets[-1] > args.total_steps:
        sys.exit("--budgets must be given and not exceed --total-steps")
    try:
        ppo_options, vlm_options = assignments(args.set, PPOConfig, VLMConfig)
    except VlmAgentError as err:
        sys.exit(str(err))
    env_options = {} if args.actions is None else {"actions": args.actions}
    envs = args.env or ["fetch", "gotoredballgrey"]
    agents = [a.strip() for a in args.agents.split(",") if a.strip()]
    if not agents or set(agents) - set(LABELS):
        sys.exit(f"--agents: a comma-separated subset of {', '.join(LABELS)}")
    if args.against is not None:
        for env in envs:
            cmp = against(env, args.out, args.against, args.seeds, budgets, args.episodes,
                          env_options)
            write_json_atomic(Path(cmp["folder"]) / f"against-{args.against.name}.json", cmp)
            report_against(cmp)
        return
    t0 = time.perf_counter()
    if not args.report and not train_cells(args, envs, agents, budgets, ppo_options,
                                           vlm_options, env_options):
        return
    rows = []
    for env in envs:
        curve = measure(env, args.out, args.seeds, budgets, args.episodes, env_options)
        curve["settings"] = args.set
        write_json_atomic(Path(curve["folder"]) / "learnability.json", curve)
        report(curve)
        rows.append(curve)
    print(json.dumps({"machine": f"{platform.machine()} {os.cpu_count()} cores",
                      "threads": torch.get_num_threads(), "wall_s": round(time.perf_counter() - t0),
                      "envs": rows}))


if __name__ == "__main__":
    main()
