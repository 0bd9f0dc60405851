"""How far below the best action does the model's prior put the others? The gaps that
``--prior-cutoff`` reads.

Plays the zero-shot policy (sampling) for ``--episodes`` episodes of up to ``--steps``
steps per env and action set, and for every state measures each action's gap: the best
action's Eq. 1 score minus its own, in nats. Printed per env: how many actions per state
are more than 4, 6, 8, 10, 12, 16, 24 and 32 nats below the best, the median and the
smallest of the states' largest gaps, and on FrozenLake the gaps of the moves into an
adjacent trap (the actions the prior should rule out for a reason). A cutoff should sit
between what the prior dislikes (the paper's envs) and what it has never heard of
(MiniGrid's native actions, spelled in tokens the model never predicted).

    python bench/priors.py
    python bench/priors.py --set model=DIR --episodes 50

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

import numpy as np

CASES = (("frozenlake", {}), ("fetch", {}), ("gotoredballgrey", {}),
         ("fetch", {"actions": "native"}), ("gotoredballgrey", {"actions": "native"}))
MARGINS = (4, 6, 8, 10, 12, 16, 24, 32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--steps", type=int, default=40, help="most steps per episode")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="a VLMConfig field (e.g. model=DIR)")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    from vlmagent.agents import make_agent
    from vlmagent.agents.config import VLMConfig
    from vlmagent.envs import make_env
    from vlmagent.errors import VlmAgentError
    from vlmagent.pretrain import oracle
    from vlmagent.settings import assignments

    try:
        (opts,) = assignments(args.set, VLMConfig)
    except VlmAgentError as err:
        sys.exit(str(err))
    rows = []
    for env_name, env_opts in CASES:
        agent = make_agent("vlm", env=env_name, env_options=env_opts, **opts)
        env = make_env(env_name, **env_opts)
        rng = torch.Generator().manual_seed(0)
        gaps, trap_gaps = [], []
        with contextlib.redirect_stdout(io.StringIO()):  # BabyAI's "Sampling rejected"
            for ep in range(args.episodes):
                obs, _ = env.reset(seed=500 + ep)
                for _ in range(args.steps):
                    batch = {"image": obs["image"][None], "text": [obs["text"]]}
                    with torch.no_grad():
                        ll = agent.action_log_likelihoods(batch)[0].double()
                    gap = (ll.max() - ll).numpy()
                    gaps.append(gap)
                    u = env.unwrapped
                    if hasattr(u, "desc") and hasattr(u, "s"):  # FrozenLake
                        row, col = divmod(int(u.s), u.desc.shape[1])
                        trap_gaps += [float(gap[a])
                                      for a in oracle.frozenlake_trap_moves(u.desc, row, col)]
                    action = int(torch.multinomial(torch.softmax(ll, 0), 1, generator=rng))
                    obs, _, term, trunc, _ = env.step(action)
                    if term or trunc:
                        break
        g = np.array(gaps)
        row = {"env": env_name, "env_options": env_opts, "states": len(g),
               "actions_below": {m: float((g > m).sum(1).mean()) for m in MARGINS},
               "largest_gap_median": float(np.median(g.max(1))),
               "largest_gap_min": float(g.max(1).min())}
        if trap_gaps:
            t = np.array(trap_gaps)
            row["trap_moves"] = {"n": len(t), "median": float(np.median(t)),
                                 **{f"above_{m}": float((t > m).mean()) for m in MARGINS}}
        rows.append(row)
        below = ", ".join(f">{m}: {v:.2f}" for m, v in row["actions_below"].items())
        label = env_name + (f" ({env_opts['actions']} actions)" if env_opts else "")
        print(f"{label}: {len(g)} states; actions per state more than N nats below the best "
              f"{below}; largest gap median {row['largest_gap_median']:.1f}, smallest "
              f"{row['largest_gap_min']:.1f}", flush=True)
        if trap_gaps:
            tm = row["trap_moves"]
            print(f"  moves into a trap: {tm['n']}, median gap {tm['median']:.1f}, above 10 "
                  f"nats {tm['above_10']:.0%}, above 12 {tm['above_12']:.0%}", flush=True)
    print(json.dumps({"machine": f"{platform.machine()} {os.cpu_count()} cores",
                      "settings": args.set, "rows": rows}))


if __name__ == "__main__":
    main()
