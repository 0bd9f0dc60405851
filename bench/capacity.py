"""Can the policy learn these tasks at all, given a perfect learning signal?

A capacity check that separates "the RL signal is too weak" from "the model and adapters
cannot represent or reach a better policy in this many steps". It plays the zero-shot
policy of the bundled model to collect ``--states`` states, labels each with the oracle's
optimal actions (:func:`vlmagent.pretrain.oracle.best_actions`: shortest hole-free path on
FrozenLake, breadth-first search over the env's actions on MiniGrid, the paper's macros or
``--actions native``), and trains what PPO trains (the LoRA adapters, and the policy head
with ``--set policy_head=true``) by behaviour cloning (``-log`` of the policy's probability
of the optimal actions) with Adam: ``--steps`` steps on minibatches of ``--batch`` (the
default preset's 8k-step PPO run takes 256 such steps).

Two fits are reported: on the cloned states, and on ``--heldout`` states of other episodes
(never cloned). A model whose features let a label on some states carry to similar ones
raises both; one that can only memorise raises the first. Then the cloned policy and the
zero-shot policy play the same ``--episodes`` evaluation episodes (paired).

    python bench/capacity.py --env gotoredballgrey --states 2048 --steps 1024 --lr 3e-3
    python bench/capacity.py --env gotoredballgrey --actions native --set policy_head=true
    python bench/capacity.py --env fetch --set model=OLD_MODEL_DIR --set lora_layers=0

``--set NAME=VALUE`` sets a VLMConfig field (cast to its type). The last line is one JSON
object.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import sys
import time
from typing import Any

import numpy as np


def collect(agent: Any, env_name: str, states: int, seed: int,
            env_options: dict[str, Any] | None = None) -> tuple[dict, list[list[int]]]:
    """States visited by the (sampling) agent, with their optimal actions (batches of 8
    episodes from env seeds ``seed * 100_000`` on, until ``states`` labelled states)."""
    import torch

    from vlmagent.envs import make_env
    from vlmagent.episodes import play_episodes, sampling
    from vlmagent.pretrain import oracle

    n = 8
    envs = [make_env(env_name, **(env_options or {})) for _ in range(n)]
    decide = sampling(agent, torch.Generator().manual_seed(seed))
    images, texts, labels = [], [], []
    first = seed * 100_000
    while len(texts) < states:
        for ep in play_episodes(envs, list(range(first, first + n)), decide,
                                label=oracle.best_actions):
            for st in ep.steps:
                if st.label:
                    images.append(st.obs["image"])
                    texts.append(st.obs["text"])
                    labels.append(st.label)
        first += n
    return {"image": np.stack(images[:states]), "text": texts[:states]}, labels[:states]


def label_mask(labels: list[list[int]], num_actions: int) -> Any:
    """(N, A) bool: the optimal actions of each state."""
    import torch

    mask = torch.zeros(len(labels), num_actions, dtype=torch.bool)
    for i, best in enumerate(labels):
        mask[i, best] = True
    return mask


def fit(agent: Any, obs: dict, mask: Any) -> float:
    """Mean probability the policy gives the optimal actions of these states."""
    import torch

    with torch.no_grad():
        p = torch.cat([agent.action_probs({"image": obs["image"][i:i + 64],
                                           "text": obs["text"][i:i + 64]})
                       for i in range(0, len(mask), 64)])
    return float((p * mask).sum(1).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="gotoredballgrey")
    parser.add_argument("--actions", default=None, help="MiniGrid: macro (default) or native")
    parser.add_argument("--states", type=int, default=1024)
    parser.add_argument("--heldout", type=int, default=512,
                        help="states of other episodes on which the fit is measured too")
    parser.add_argument("--steps", type=int, default=256)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--lr", type=float, default=1e-3, help="the adapters' learning rate")
    parser.add_argument("--head-lr", type=float, default=1e-3,
                        help="the policy head's learning rate (with policy_head=true)")
    parser.add_argument("--every", type=int, default=0,
                        help="print both fits every this many steps (0: at the end only)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="VLMConfig field (e.g. lora_layers=0, policy_head=true)")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    from vlmagent import runs
    from vlmagent.agents.config import VLMConfig
    from vlmagent.errors import VlmAgentError
    from vlmagent.heldout import final_vs_start
    from vlmagent.settings import assignments

    try:
        (opts,) = assignments(args.set, VLMConfig)
    except VlmAgentError as err:
        sys.exit(str(err))
    env_options = {} if args.actions is None else {"actions": args.actions}
    agent = runs.build_agent("vlm", args.env, env_options,
                             runs.agent_options("vlm", "default", opts), args.seed)
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):  # BabyAI's "Sampling rejected"
        obs, labels = collect(agent, args.env, args.states, args.seed, env_options)
        held_obs, held_labels = collect(agent, args.env, args.heldout, args.seed + 50,
                                        env_options)
    mask = label_mask(labels, agent.num_actions)
    held_mask = label_mask(held_labels, agent.num_actions)

    def report(step: int) -> tuple[float, float]:
        pair = fit(agent, obs, mask), fit(agent, held_obs, held_mask)
        if args.every:
            print(f"  step {step}: P(optimal) {pair[0]:.3f} cloned states, {pair[1]:.3f} "
                  f"held-out states ({time.perf_counter() - t0:.0f} s)", flush=True)
        return pair

    before = report(0)
    lrs = {"policy": args.lr, "head": args.head_lr}
    groups = [{"params": ps, "lr": lrs[name]}
              for name, ps in agent.trainable_groups().items() if name in lrs and ps]
    opt = torch.optim.Adam(groups, eps=1e-8)
    rng = np.random.default_rng(args.seed)
    agent.train()
    for step in range(1, args.steps + 1):
        idx = rng.choice(len(labels), size=args.batch, replace=False)
        batch = {"image": obs["image"][idx], "text": [obs["text"][i] for i in idx]}
        logits, _ = agent.policy(batch)
        logp = torch.log_softmax(logits, -1)
        loss = -torch.logsumexp(logp.masked_fill(~mask[idx], -1e9), -1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if args.every and step % args.every == 0 and step < args.steps:
            report(step)
    agent.eval()
    after = report(args.steps)
    train_s = time.perf_counter() - t0
    with contextlib.redirect_stdout(io.StringIO()):
        held = final_vs_start(agent, args.env, episodes=args.episodes, seed=args.seed,
                              env_options=env_options)
    d = held.diff
    print(f"{args.env}: P(optimal) on the cloned states {before[0]:.3f} -> {after[0]:.3f}, on "
          f"held-out states {before[1]:.3f} -> {after[1]:.3f} after {args.steps} cloning "
          f"steps; return zero-shot {d.mean_b:.3f} -> cloned {d.mean_a:.3f} "
          f"({d.mean_diff:+.3f}, t {d.t:.1f}, n {d.n}); {train_s:.0f} s")
    print(json.dumps({
        "env": args.env, "env_options": env_options, "states": len(labels),
        "heldout_states": len(held_labels), "steps": args.steps, "batch": args.batch,
        "lr": args.lr, "head_lr": args.head_lr, "settings": args.set,
        "optimal_prob_before": before[0], "optimal_prob_after": after[0],
        "heldout_optimal_prob_before": before[1], "heldout_optimal_prob_after": after[1],
        "zeroshot": d.mean_b, "cloned": d.mean_a, "diff": d.mean_diff, "t": d.t, "n": d.n,
        "train_s": round(train_s, 1),
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
    }))


if __name__ == "__main__":
    main()
