"""Does PPO's advantage point at better actions? The learning signal, checked against the oracle.

Plays the zero-shot policy of the bundled model (sampling, as PPO's rollouts do), labels
every step with the oracle's optimal actions (``bench/capacity.py``'s ``best_actions``)
and computes the advantages PPO would use with a critic that knows nothing (the value
head's features explain none of the return, ``bench/critic.py``): the discounted Monte
Carlo return minus its mean (``--baseline mean``) or the return itself (``none``). Printed: how often the sampled action is optimal, the mean
advantage of optimal and of other actions with a Welch t, and the fraction of the
advantage's variance that the action's optimality explains (its squared point-biserial
correlation). A signal PPO can follow has optimal actions clearly above the others; the
correlation says how many samples one unit of signal costs (about 1 / r^2).

    python bench/advantage.py --env gotoredballgrey --steps 2048
    python bench/advantage.py --env frozenlake --gamma 0.99

The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from capacity import best_actions  # noqa: E402  (a sibling bench script)


def play(agent, env_name: str, steps: int, seed: int, num_envs: int = 8) -> list[dict]:
    """Finished episodes of the sampling agent: per step the reward, whether the action
    was optimal (None where the oracle has no answer) and the action."""
    import torch

    from vlmagent.envs import make_env

    envs = [make_env(env_name) for _ in range(num_envs)]
    rng = torch.Generator().manual_seed(seed)
    next_seed = [seed * 100_000 + i for i in range(num_envs)]
    obs, current = [], []
    for i, env in enumerate(envs):
        o, _ = env.reset(seed=next_seed[i])
        next_seed[i] += num_envs
        obs.append(o)
        current.append({"rewards": [], "optimal": [], "actions": []})
    episodes, taken = [], 0
    while taken < steps:
        probs = agent.action_probs({"image": np.stack([o["image"] for o in obs]),
                                    "text": [o["text"] for o in obs]})
        for i, env in enumerate(envs):
            best = best_actions(env)
            a = int(torch.multinomial(probs[i], 1, generator=rng))
            o, r, term, trunc, _ = env.step(a)
            ep = current[i]
            ep["rewards"].append(float(r))
            ep["optimal"].append((a in best) if best else None)
            ep["actions"].append(a)
            taken += 1
            if term or trunc:
                episodes.append(ep)
                current[i] = {"rewards": [], "optimal": [], "actions": []}
                o, _ = env.reset(seed=next_seed[i])
                next_seed[i] += num_envs
            obs[i] = o
    return episodes


def returns_to_go(rewards: list[float], gamma: float) -> np.ndarray:
    out, g = np.zeros(len(rewards)), 0.0
    for t in range(len(rewards) - 1, -1, -1):
        g = rewards[t] + gamma * g
        out[t] = g
    return out


def signal(episodes: list[dict], gamma: float, baseline: str) -> dict:
    adv, opt = [], []
    for ep in episodes:
        g = returns_to_go(ep["rewards"], gamma)
        for t, o in enumerate(ep["optimal"]):
            if o is not None:
                adv.append(g[t])
                opt.append(o)
    adv, opt = np.asarray(adv), np.asarray(opt, dtype=bool)
    if baseline == "mean":
        adv = adv - adv.mean()
    a, b = adv[opt], adv[~opt]
    se = np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    r = np.corrcoef(adv, opt.astype(float))[0, 1]
    return {
        "samples": int(len(adv)),
        "episodes": len(episodes),
        "optimal_fraction": float(opt.mean()),
        "adv_optimal": float(a.mean()),
        "adv_other": float(b.mean()),
        "t": float((a.mean() - b.mean()) / se),
        "r2": float(r * r),
        "mean_return": float(np.mean([returns_to_go(e["rewards"], 1.0)[0] for e in episodes])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="gotoredballgrey")
    parser.add_argument("--steps", type=int, default=2048)
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--baseline", choices=("mean", "none"), default="mean")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")

    from vlmagent import runs
    from vlmagent.ppo.trainer import seed_everything

    seed_everything(args.seed)
    agent = runs.build_agent("vlm", args.env, {}, runs.agent_options("vlm", "default", {}),
                             args.seed)
    agent.eval()
    with contextlib.redirect_stdout(io.StringIO()):
        episodes = play(agent, args.env, args.steps, args.seed)
    s = signal(episodes, args.gamma, args.baseline)
    print(f"{args.env}: {s['samples']} steps in {s['episodes']} episodes (return "
          f"{s['mean_return']:.3f}), optimal action sampled {s['optimal_fraction']:.3f}; "
          f"advantage of optimal actions {s['adv_optimal']:+.3f} vs others "
          f"{s['adv_other']:+.3f} (Welch t {s['t']:.1f}); r^2 {s['r2']:.4f}")
    print(json.dumps({"env": args.env, "gamma": args.gamma, "baseline": args.baseline, **s,
                      "machine": f"{platform.machine()} {os.cpu_count()} cores"}))


if __name__ == "__main__":
    main()
