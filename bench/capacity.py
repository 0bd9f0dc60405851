"""Can the LoRA policy learn these tasks at all, given a perfect learning signal?

A capacity check that separates "the RL signal is too weak" from "the model and adapters
cannot represent or reach a better policy in this many steps". It plays the zero-shot
policy of the bundled model to collect ``--states`` states, labels each with the oracle's
optimal actions (``vlmagent.pretrain.oracle``: shortest hole-free path on FrozenLake,
breadth-first search over the paper's macro actions on MiniGrid), and trains the LoRA
adapters by behaviour cloning (``-log`` of the policy's probability of the optimal
actions) with the PPO preset's optimizer settings: ``--steps`` Adam steps on minibatches
of ``--batch`` (the default preset's 8k-step run takes 256 such steps). Then the cloned
policy and the zero-shot policy play the same ``--episodes`` evaluation episodes.

    python bench/capacity.py --env gotoredballgrey
    python bench/capacity.py --env frozenlake --steps 256 --lr 1e-3

If cloning with as many steps as a PPO run reaches a much better policy, the adapters can
carry the improvement and PPO's advantage signal is what falls short. The last line is
one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import time

import numpy as np


def best_actions(env) -> list[int]:
    """The oracle's optimal actions in the env's current state (empty: none/terminal)."""
    from vlmagent.pretrain import oracle

    u = env.unwrapped
    if hasattr(u, "desc") and hasattr(u, "s"):  # FrozenLake
        row, col = divmod(int(u.s), u.desc.shape[1])
        return oracle.frozenlake_best_actions(u.desc, row, col)
    task, targets = oracle.env_task(u)
    return oracle.minigrid_best_actions(u.grid, u.agent_pos, u.agent_dir, targets, task)


def collect(agent, env_name: str, states: int, seed: int) -> tuple[dict, list[list[int]]]:
    """States visited by the (sampling) agent, with their optimal actions (batches of 8
    episodes until ``states`` labelled states are seen)."""
    import torch

    from vlmagent.envs import make_env
    from vlmagent.episodes import play_episodes, sampling

    n = 8
    envs = [make_env(env_name) for _ in range(n)]
    rng = torch.Generator().manual_seed(seed)

    decide = sampling(agent, rng)

    images, texts, labels = [], [], []
    first = seed * 100_000
    while len(texts) < states:
        for ep in play_episodes(envs, list(range(first, first + n)), decide, label=best_actions):
            for st in ep.steps:
                if st.label:
                    images.append(st.obs["image"])
                    texts.append(st.obs["text"])
                    labels.append(st.label)
        first += n
    return {"image": np.stack(images[:states]), "text": texts[:states]}, labels[:states]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="gotoredballgrey")
    parser.add_argument("--states", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=256)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="VLMConfig field (e.g. lora_alpha=128)")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    from vlmagent import runs
    from vlmagent.heldout import final_vs_start
    from vlmagent.seeding import seed_everything

    opts = {}
    for pair in args.set:
        k, _, v = pair.partition("=")
        opts[k] = float(v) if k.startswith("lora_alpha") else v
    seed_everything(args.seed)
    agent = runs.build_agent("vlm", args.env, {}, runs.agent_options("vlm", "default", opts),
                             args.seed)
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        obs, labels = collect(agent, args.env, args.states, args.seed)
    mask = torch.zeros(len(labels), agent.num_actions, dtype=torch.bool)
    for i, best in enumerate(labels):
        mask[i, best] = True

    def accuracy() -> float:
        with torch.no_grad():
            p = torch.cat([agent.action_probs({"image": obs["image"][i:i + 64],
                                               "text": obs["text"][i:i + 64]})
                           for i in range(0, len(labels), 64)])
        return float((p * mask).sum(1).mean())

    before = accuracy()
    params = agent.trainable_groups()["policy"]
    opt = torch.optim.Adam(params, lr=args.lr, eps=1e-8)
    rng = np.random.default_rng(args.seed)
    agent.train()
    for _ in range(args.steps):
        idx = rng.choice(len(labels), size=args.batch, replace=False)
        batch = {"image": obs["image"][idx], "text": [obs["text"][i] for i in idx]}
        logits, _ = agent.policy(batch)
        logp = torch.log_softmax(logits, -1)
        loss = -torch.logsumexp(logp.masked_fill(~mask[idx], -1e9), -1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = accuracy()
    train_s = time.perf_counter() - t0
    with contextlib.redirect_stdout(io.StringIO()):
        held = final_vs_start(agent, args.env, episodes=args.episodes, seed=args.seed)
    d = held.diff
    print(f"{args.env}: probability on optimal actions {before:.3f} -> {after:.3f} after "
          f"{args.steps} cloning steps; return zero-shot {d.mean_b:.3f} -> cloned "
          f"{d.mean_a:.3f} ({d.mean_diff:+.3f}, t {d.t:.1f}, n {d.n}); {train_s:.0f} s")
    print(json.dumps({
        "env": args.env, "states": len(labels), "steps": args.steps, "lr": args.lr,
        "settings": args.set, "optimal_prob_before": before, "optimal_prob_after": after,
        "zeroshot": d.mean_b, "cloned": d.mean_a, "diff": d.mean_diff, "t": d.t, "n": d.n,
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
    }))


if __name__ == "__main__":
    main()
