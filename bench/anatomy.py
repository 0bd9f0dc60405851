"""Failure anatomy: how the zero-shot policy's evaluation episodes fail, and whether
training moves the probability of the fatal action in the states that matter.

Plays the bundled model's zero-shot policy on vlmagent's fixed evaluation episodes (the
same episodes, sampler seeds included, as ``vlmagent zeroshot``), classifies every failed
episode, and for the states where a fatal action exists measures its probability:

- frozenlake: a failure fell into a trap (terminated without reward) or timed out; the
  fatal actions of a state are the moves into an adjacent trap (the description lists
  adjacent traps, so the policy could avoid them);
- fetch: a failure picked up a wrong object (terminated without reward) or timed out; the
  fatal action is ``pick up`` when the object in front is not one the mission asks for;
- gotoredballgrey: a failure timed out; there is no fatal action, so the measure is the
  probability of the oracle's optimal actions in the states of failed episodes.

A timed-out episode's ``timed_out_revisits`` is the share of its steps taken from a place
it had already acted from (a loop: near 1).

With ``--checkpoint DIR`` (a trained run or one of its checkpoints) the trained policy is
measured on the SAME states (the zero-shot episodes' observations), paired, and plays the
same evaluation episodes itself. The last line is one JSON object.

    python bench/anatomy.py --env frozenlake --episodes 200
    python bench/anatomy.py --env frozenlake --checkpoint runs/learning/frozenlake/seed1/final
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from collections import Counter
from typing import Any

import numpy as np

ENVS = ("frozenlake", "fetch", "gotoredballgrey")


def _labels(env: Any) -> dict[str, Any]:
    """What the oracle says of the env's state: fatal and optimal action indices."""
    from vlmagent.pretrain import oracle

    u = env.unwrapped
    names = list(env.get_wrapper_attr("action_names"))
    if hasattr(u, "desc") and hasattr(u, "s"):  # FrozenLake
        row, col = divmod(int(u.s), u.desc.shape[1])
        return {"fatal": list(oracle.frozenlake_trap_moves(u.desc, row, col)),
                "best": list(oracle.frozenlake_best_actions(u.desc, row, col)),
                "where": (row, col)}
    task, targets = oracle.env_task(u)
    best = list(oracle.minigrid_best_actions(u.grid, u.agent_pos, u.agent_dir, targets, task))
    fatal = []
    fx, fy = oracle.front_pos(int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir))
    ahead = u.grid.get(fx, fy) if 0 <= fx < u.grid.width and 0 <= fy < u.grid.height else None
    pickable = ahead is not None and ahead.type in ("key", "ball", "box")
    if task == "pickup" and pickable and (fx, fy) not in set(map(tuple, targets)):
        fatal = [names.index("pick up")]
    where = (int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir))
    return {"fatal": fatal, "best": best, "where": where}


def classify(env_name: str, ep: Any) -> str:
    """``success``, or how the episode failed."""
    if ep.ret > 0:
        return "success"
    last = ep.steps[-1]
    if last.truncated and not last.terminated:
        return "timed out"
    return {"frozenlake": "fell into a trap", "fetch": "picked a wrong object"}.get(
        env_name, "ended without reward")


def revisits(ep: Any) -> float:
    """Share of an episode's steps taken from a place (cell, and heading in MiniGrid)
    the agent had already acted from: 0 for a path, near 1 for a loop."""
    seen = {st.label["where"] for st in ep.steps}
    return 1.0 - len(seen) / len(ep.steps)


def play(agent: Any, env_name: str, episodes: int, seed: int,
         label: Any = None) -> list[Any]:
    """The evaluation episodes of ``vlmagent.evaluate`` (same seeds and sampler), with each
    step's observation, action probabilities and oracle labels (``label(env)``, default
    :func:`_labels`)."""
    import torch

    from vlmagent.envs import make_env
    from vlmagent.episodes import play_episodes
    from vlmagent.evaluate import eval_seeds

    seeds = eval_seeds(seed, episodes)
    envs = [make_env(env_name) for _ in range(min(4, episodes))]
    rngs: dict[int, torch.Generator] = {}

    def decide(batch: dict[str, Any], running: list[int]) -> tuple[list[int], list[Any]]:
        probs = agent.action_probs(batch).cpu()
        actions = []
        for row, i in enumerate(running):
            rng = rngs.setdefault(i, torch.Generator().manual_seed(seeds[i]))
            actions.append(int(torch.multinomial(probs[row], 1, generator=rng)))
        return actions, [probs[row].double().numpy() for row in range(len(running))]

    return play_episodes(envs, seeds, decide, label=label or _labels)


def measure(env_name: str, played: list[Any], states_probs: np.ndarray | None = None
            ) -> dict[str, Any]:
    """Failure classes and the fatal (or optimal) action's probability on its states."""
    classes = Counter(classify(env_name, ep) for ep in played)
    failures = {k: v for k, v in classes.items() if k != "success"}
    rows = []  # (episode class, P(fatal), P(best), has fatal)
    for ep in played:
        kind = classify(env_name, ep)
        for st in ep.steps:
            p = st.info
            fatal, best = st.label["fatal"], st.label["best"]
            rows.append((kind, float(p[fatal].sum()) if fatal else None,
                         float(p[best].sum()) if best else None))
    timed_out = [revisits(ep) for ep in played if classify(env_name, ep) == "timed out"]
    return {"classes": dict(classes), "most_common_failure": max(failures, key=failures.get)
            if failures else None, "rows": rows,
            "timed_out_revisits": float(np.mean(timed_out)) if timed_out else None}


def probs_on(agent: Any, steps: list[Any], idx: list[int]) -> np.ndarray:
    """The policy's action probabilities on the observations of ``steps[i]``, i in idx."""
    import torch

    out = [np.zeros((0, agent.num_actions))]
    for k in range(0, len(idx), 32):
        chunk = [steps[i] for i in idx[k:k + 32]]
        obs = {"image": np.stack([s.obs["image"] for s in chunk]),
               "text": [s.obs["text"] for s in chunk]}
        with torch.no_grad():
            out.append(agent.action_probs(obs).double().cpu().numpy())
    return np.concatenate(out)


def p_of(steps: list[Any], probs: np.ndarray, idx: list[int], key: str) -> np.ndarray:
    """Per state: the probability of its ``key`` ("fatal" or "best") actions."""
    return np.array([probs[j][steps[i].label[key]].sum() for j, i in enumerate(idx)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", action="append", choices=ENVS)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed")
    ap.add_argument("--checkpoint", help="a trained run (or checkpoint) to compare")
    ap.add_argument("--model", default="tiny")
    args = ap.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from vlmagent.agents import make_agent
    from vlmagent.checkpoint import rebuild_agent
    from vlmagent.rundir import latest_checkpoint
    from vlmagent.stats import paired_diff

    envs = args.env
    if not envs:
        envs = ([latest_checkpoint(args.checkpoint).info["env"]] if args.checkpoint
                else list(ENVS))
    out = []
    for env_name in envs:
        zero = make_agent("vlm", env=env_name, model=args.model)
        played = play(zero, env_name, args.episodes, args.seed)
        base = measure(env_name, played)
        row: dict[str, Any] = {"env": env_name, "episodes": args.episodes,
                               "classes": base["classes"],
                               "most_common_failure": base["most_common_failure"],
                               "timed_out_revisits": base["timed_out_revisits"]}
        steps = [st for ep in played for st in ep.steps]
        fatal_idx = [i for i, st in enumerate(steps) if st.label["fatal"]]
        failed_best = [i for i, (ep, st) in enumerate(
            (ep, st) for ep in played for st in ep.steps)
            if classify(env_name, ep) != "success" and st.label["best"]]

        zf = p_of(steps, probs_on(zero, steps, fatal_idx), fatal_idx, "fatal")
        zb = p_of(steps, probs_on(zero, steps, failed_best), failed_best, "best")
        row["fatal_states"] = len(fatal_idx)
        row["p_fatal_zero_shot"] = float(zf.mean()) if zf.size else None
        row["failed_states_with_optimal"] = len(failed_best)
        row["p_optimal_in_failed_zero_shot"] = float(zb.mean()) if zb.size else None
        if args.checkpoint:
            trained = rebuild_agent(latest_checkpoint(args.checkpoint))
            tf = p_of(steps, probs_on(trained, steps, fatal_idx), fatal_idx, "fatal")
            tb = p_of(steps, probs_on(trained, steps, failed_best), failed_best, "best")
            row["p_fatal_trained"] = float(tf.mean()) if tf.size else None
            row["p_fatal_diff"] = paired_diff(tf, zf).to_dict() if tf.size > 1 else None
            row["p_optimal_in_failed_trained"] = float(tb.mean()) if tb.size else None
            row["p_optimal_diff"] = paired_diff(tb, zb).to_dict() if tb.size > 1 else None
            mine = measure(env_name, play(trained, env_name, args.episodes, args.seed))
            row["trained_classes"] = mine["classes"]
            row["trained_timed_out_revisits"] = mine["timed_out_revisits"]
        out.append(row)
        print(json.dumps(row), flush=True)
    print(json.dumps({"machine": f"{platform.machine()} {os.cpu_count()} cores",
                      "rows": out}))


if __name__ == "__main__":
    main()
