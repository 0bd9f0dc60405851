"""Does PPO's advantage point at better actions? The learning signal, checked against the oracle.

Plays the zero-shot policy of the bundled model (sampling, as PPO's rollouts do), labels
every step with the oracle's optimal actions (:func:`vlmagent.pretrain.oracle.best_actions`)
and computes the advantages PPO would use: the discounted Monte Carlo return minus a
baseline (see :func:`signal`), for several discounts. Printed per (gamma, baseline): the
mean advantage of optimal and of other actions with a Welch t, and r^2, the share of the
advantage's variance that the action's optimality explains. A signal PPO can follow has
optimal actions clearly above the others; 1 / r^2 is about how many PPO samples carry
the information of one labelled (cloning) sample.

    python bench/advantage.py --env gotoredballgrey --steps 2048
    python bench/advantage.py --env frozenlake --gamma 0.99,0.9

The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform

import numpy as np


def oracle_distance(env) -> int:
    """Steps (macros on MiniGrid) from the current state to success on the shortest
    path; -1 when unreachable."""
    from vlmagent.pretrain import oracle

    u = env.unwrapped
    if hasattr(u, "desc") and hasattr(u, "s"):  # FrozenLake
        row, col = divmod(int(u.s), u.desc.shape[1])
        return int(oracle.frozenlake_distances(u.desc)[row, col])
    task, targets = oracle.env_task(u)
    return oracle.minigrid_distance(u.grid, u.agent_pos, u.agent_dir, targets, task)


def play(agent, env_name: str, steps: int, seed: int, num_envs: int = 8) -> list[dict]:
    """Finished episodes of the sampling agent (batches of ``num_envs`` episodes until
    ``steps`` are taken): per step the reward, whether the action was optimal (None where
    the oracle has no answer), the action and the oracle distance."""
    import torch

    from vlmagent.envs import make_env
    from vlmagent.episodes import play_episodes, sampling
    from vlmagent.pretrain.oracle import best_actions

    envs = [make_env(env_name) for _ in range(num_envs)]
    rng = torch.Generator().manual_seed(seed)

    decide = sampling(agent, rng)

    episodes, taken, first = [], 0, seed * 100_000
    while taken < steps:
        seeds = list(range(first, first + num_envs))
        first += num_envs
        for ep in play_episodes(envs, seeds, decide, observations=False,
                                label=lambda env: (best_actions(env), oracle_distance(env))):
            episodes.append({
                "rewards": [st.reward for st in ep.steps],
                "optimal": [(st.action in st.label[0]) if st.label[0] else None
                            for st in ep.steps],
                "actions": [st.action for st in ep.steps],
                "distance": [st.label[1] for st in ep.steps],
            })
            taken += ep.length
    return episodes


def returns_to_go(rewards: list[float], gamma: float) -> np.ndarray:
    out, g = np.zeros(len(rewards)), 0.0
    for t in range(len(rewards) - 1, -1, -1):
        g = rewards[t] + gamma * g
        out[t] = g
    return out


def signal(episodes: list[dict], gamma: float, baseline: str) -> dict:
    """How well the advantage (return-to-go minus ``baseline``) separates optimal actions
    from the others: their mean advantages, a Welch t and the squared point-biserial
    correlation r^2 (the share of the advantage's variance that optimality explains).

    Baselines: ``none``; ``mean`` (a constant, what a critic that reads nothing gives);
    ``distance`` (the mean return-to-go of the steps at the same oracle distance from
    success: a critic that knows the one state feature that matters, an upper reference).
    """
    adv, opt, dist = [], [], []
    for ep in episodes:
        g = returns_to_go(ep["rewards"], gamma)
        for t, o in enumerate(ep["optimal"]):
            if o is not None:
                adv.append(g[t])
                opt.append(o)
                dist.append(ep["distance"][t])
    adv, opt, dist = np.asarray(adv), np.asarray(opt, dtype=bool), np.asarray(dist)
    if baseline == "mean":
        adv = adv - adv.mean()
    elif baseline == "distance":
        base = np.zeros_like(adv)
        for d in np.unique(dist):
            base[dist == d] = adv[dist == d].mean()
        adv = adv - base
    a, b = adv[opt], adv[~opt]
    se = np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    r = np.corrcoef(adv, opt.astype(float))[0, 1]
    return {
        "gamma": gamma,
        "baseline": baseline,
        "samples": int(len(adv)),
        "adv_optimal": float(a.mean()),
        "adv_other": float(b.mean()),
        "t": float((a.mean() - b.mean()) / se),
        "r2": float(r * r),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="gotoredballgrey")
    parser.add_argument("--steps", type=int, default=2048)
    parser.add_argument("--gamma", default="0.99,0.95,0.9", help="comma-separated")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")

    from vlmagent import runs
    from vlmagent.seeding import seed_everything

    seed_everything(args.seed)
    agent = runs.build_agent("vlm", args.env, {}, runs.agent_options("vlm", "default", {}),
                             args.seed)
    agent.eval()
    with contextlib.redirect_stdout(io.StringIO()):
        episodes = play(agent, args.env, args.steps, args.seed)
    rows = [signal(episodes, float(g), b) for g in args.gamma.split(",")
            for b in ("none", "mean", "distance")]
    labelled = [o for e in episodes for o in e["optimal"] if o is not None]
    ret = float(np.mean([sum(e["rewards"]) for e in episodes]))
    print(f"{args.env}: {len(labelled)} labelled steps in {len(episodes)} episodes (return "
          f"{ret:.3f}), optimal action sampled {np.mean(labelled):.3f}")
    print(f"{'gamma':>6} {'baseline':>9} {'adv optimal':>12} {'adv other':>10} {'t':>6} "
          f"{'r^2':>7}")
    for r in rows:
        print(f"{r['gamma']:>6} {r['baseline']:>9} {r['adv_optimal']:>+12.3f} "
              f"{r['adv_other']:>+10.3f} {r['t']:>6.1f} {r['r2']:>7.4f}")
    print(json.dumps({"env": args.env, "episodes": len(episodes), "mean_return": ret,
                      "optimal_fraction": float(np.mean(labelled)), "rows": rows,
                      "machine": f"{platform.machine()} {os.cpu_count()} cores"}))


if __name__ == "__main__":
    main()
