"""PPO throughput: our trainer against a straightforward CleanRL-style loop, and VLM PPO
with shared-prefix against full-forward scoring.

- cnn: env steps/s of ``vlmagent.ppo.trainer.train`` with the CNN agent against the
  inline CleanRL-style loop below (same env, same network, same hyperparameters, same
  number of steps; both timed end to end including env construction). They alternate
  ``--repeat`` times; the best of each is kept. Target: ratio ours/cleanrl >= ~1 (ours
  also keeps the text in the buffer, writes metrics and checkpoints).
- vlm: env steps/s and peak resident memory of PPO on a tiny local Idefics v1 (built in
  a temp dir, random weights) with ``scoring=prefix`` and ``scoring=full``. Each runs
  in its own subprocess so the peak RSS (``ru_maxrss``) is its own; ``load_rss_mb`` is
  the peak before training (model loaded), ``peak_rss_mb`` after.

- split: where the bundled model's time goes in the default VLM preset, per env: seconds
  in rollouts (acting) and in updates (PPO epochs), and env steps/s, with the adapters on
  every layer (``--lora-layers 0``, the paper's layout) and on the top layer only (the
  default), each in its own subprocess.

Run: ``python bench/ppo.py [--steps N] [--repeat R] [--vlm-steps N] [--vlm-size tiny|20m]
[--no-vlm]``, or ``python bench/ppo.py --split [--split-steps 2048]``. The last line is one
JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

ENV = "MiniGrid-Empty-5x5-v0"
VLM_ENV = "MiniGrid-Empty-5x5-v0"


def cnn_config(steps: int):
    from vlmagent.ppo.config import preset

    # No closing held-out comparison: the CleanRL loop has none, and it is not PPO time.
    return replace(preset("default", "cnn"), total_steps=steps, num_envs=4, num_steps=128, seed=1,
                   final_eval_episodes=0)


def ours(steps: int, image_size: int) -> float:
    from vlmagent.agents.cnn import CNNAgent
    from vlmagent.envs import action_names
    from vlmagent.ppo.trainer import train
    from vlmagent.seeding import seed_everything

    config = cnn_config(steps)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        seed_everything(config.seed)
        agent = CNNAgent(action_names(ENV), image_size=image_size)
        train(agent, ENV, config, Path(tmp) / "run", env_options={"image_size": image_size})
        return steps / (time.perf_counter() - t0)


def cleanrl(steps: int, image_size: int) -> float:
    """CleanRL's ppo.py loop, inline, on the same env and network."""
    from vlmagent.agents.cnn import CNNAgent
    from vlmagent.envs import action_names, make_vec_env
    from vlmagent.seeding import seed_everything

    args = cnn_config(steps)
    t0 = time.perf_counter()
    seed_everything(args.seed)
    envs = make_vec_env(ENV, args.num_envs, image_size=image_size)
    agent = CNNAgent(action_names(ENV), image_size=image_size)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.lr, eps=1e-5)
    n, t_max = args.num_envs, args.num_steps
    batch_size = n * t_max
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = args.total_steps // batch_size

    obs = torch.zeros((t_max, n, image_size, image_size, 3), dtype=torch.uint8)
    actions = torch.zeros((t_max, n), dtype=torch.long)
    logprobs = torch.zeros((t_max, n))
    rewards = torch.zeros((t_max, n))
    dones = torch.zeros((t_max, n))
    values = torch.zeros((t_max, n))

    next_obs, _ = envs.reset(seed=args.seed)
    next_obs = torch.as_tensor(next_obs["image"])
    next_done = torch.zeros(n)
    for iteration in range(1, num_iterations + 1):
        if args.anneal_lr:
            frac = 1.0 - (iteration - 1.0) / num_iterations
            optimizer.param_groups[0]["lr"] = frac * args.lr
        for step in range(t_max):
            obs[step] = next_obs
            dones[step] = next_done
            with torch.no_grad():
                action, logprob, value = agent.act({"image": next_obs})
            actions[step], logprobs[step], values[step] = action, logprob, value
            o, reward, term, trunc, _ = envs.step(action.numpy())
            next_obs = torch.as_tensor(o["image"])
            next_done = torch.as_tensor(np.logical_or(term, trunc), dtype=torch.float32)
            rewards[step] = torch.as_tensor(reward, dtype=torch.float32)
        with torch.no_grad():
            next_value = agent.policy({"image": next_obs})[1]
            advantages = torch.zeros_like(rewards)
            lastgaelam = 0
            for t in reversed(range(t_max)):
                if t == t_max - 1:
                    nextnonterminal = 1.0 - next_done
                    nextvalues = next_value
                else:
                    nextnonterminal = 1.0 - dones[t + 1]
                    nextvalues = values[t + 1]
                delta = rewards[t] + args.gamma * nextvalues * nextnonterminal - values[t]
                lastgaelam = delta + args.gamma * args.gae_lambda * nextnonterminal * lastgaelam
                advantages[t] = lastgaelam
            returns = advantages + values
        b_obs = obs.reshape((-1, image_size, image_size, 3))
        b_logprobs, b_actions = logprobs.reshape(-1), actions.reshape(-1)
        b_advantages, b_returns, b_values = (
            advantages.reshape(-1), returns.reshape(-1), values.reshape(-1)
        )
        b_inds = np.arange(batch_size)
        for _epoch in range(args.update_epochs):
            np.random.shuffle(b_inds)
            for start in range(0, batch_size, minibatch_size):
                mb_inds = b_inds[start : start + minibatch_size]
                newlogprob, entropy, newvalue = agent.evaluate_actions(
                    {"image": b_obs[mb_inds]}, b_actions[mb_inds]
                )
                logratio = newlogprob - b_logprobs[mb_inds]
                ratio = logratio.exp()
                mb_advantages = b_advantages[mb_inds]
                mb_advantages = (mb_advantages - mb_advantages.mean()) / (
                    mb_advantages.std() + 1e-8
                )
                pg_loss1 = -mb_advantages * ratio
                clipped = torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
                pg_loss2 = -mb_advantages * clipped
                pg_loss = torch.max(pg_loss1, pg_loss2).mean()
                v_loss_unclipped = (newvalue - b_returns[mb_inds]) ** 2
                v_clipped = b_values[mb_inds] + torch.clamp(
                    newvalue - b_values[mb_inds], -args.clip_coef, args.clip_coef
                )
                v_loss_clipped = (v_clipped - b_returns[mb_inds]) ** 2
                v_loss = 0.5 * torch.max(v_loss_unclipped, v_loss_clipped).mean()
                loss = pg_loss - args.ent_coef * entropy.mean() + v_loss * args.vf_coef
                optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()
    envs.close()
    return args.total_steps / (time.perf_counter() - t0)


def vlm_child(model_dir: str, scoring: str, steps: int) -> dict:
    """One VLM PPO run in this process; returns its figures."""
    from vlmagent.agents import make_agent
    from vlmagent.ppo.config import preset
    from vlmagent.ppo.trainer import train
    from vlmagent.seeding import seed_everything

    seed_everything(0)
    agent = make_agent("vlm", env=VLM_ENV, env_options={"image_size": 32}, model=model_dir,
                       scoring=scoring, lora_r=8)
    load_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    config = replace(preset("default", "vlm"), num_envs=2, num_steps=8, total_steps=steps,
                     num_minibatches=2, grad_accum=2, seed=0, final_eval_episodes=0)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        train(agent, VLM_ENV, config, Path(tmp) / "run", env_options={"image_size": 32})
        elapsed = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {
        "sps": round(steps / elapsed, 2),
        "load_rss_mb": round(load_rss, 1),
        "peak_rss_mb": round(peak, 1),
    }


def vlm(steps: int, size: str) -> dict:
    from vlmagent.testing.tiny import build_tiny_model

    out: dict = {"model": f"tiny idefics ({size}), fp32, CPU", "steps": steps}
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = str(build_tiny_model("idefics", Path(tmp) / "m", size=size))
        for scoring in ("prefix", "full"):
            proc = subprocess.run(
                [sys.executable, __file__, "--child", model_dir, scoring, str(steps),
                 "--threads", str(torch.get_num_threads())],
                capture_output=True, text=True, check=True,
            )
            out[scoring] = json.loads(proc.stdout.strip().splitlines()[-1])
            print(f"vlm {scoring}: {out[scoring]}", flush=True)
    out["prefix_speedup"] = round(out["prefix"]["sps"] / out["full"]["sps"], 3)
    return out


def split_child(env: str, lora_layers: int, steps: int) -> dict:
    """One default-preset VLM run of the bundled model in this process, timed by phase."""
    import vlmagent.ppo.rollout as rollout
    import vlmagent.ppo.trainer as trainer
    from vlmagent import runs

    spent = {"rollout": 0.0, "update": 0.0}

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[name] += time.perf_counter() - t0
        return wrapper

    # The fragment source imports collect_rollout from its module when it collects.
    rollout.collect_rollout = timed("rollout", rollout.collect_rollout)
    trainer.ppo_update = timed("update", trainer.ppo_update)
    config = runs.ppo_config("vlm", "default", {"total_steps": steps, "final_eval_episodes": 0})
    options = runs.agent_options("vlm", "default", {"lora_layers": lora_layers})
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = runs.start_training("vlm", env, config, Path(tmp) / "run", env_options={},
                                  agent_options=options)
        total = time.perf_counter() - t0
    return {"env": env, "lora_layers": lora_layers, "steps": res.global_step,
            "sps": res.last_metrics["sps"], "rollout_s": round(spent["rollout"], 1),
            "update_s": round(spent["update"], 1), "total_s": round(total, 1)}


def split(steps: int) -> list[dict]:
    rows = []
    for env in ("frozenlake", "fetch", "gotoredballgrey"):
        for layers in (0, 1, 2):
            proc = subprocess.run(
                [sys.executable, __file__, "--split-child", env, str(layers), str(steps),
                 "--threads", str(torch.get_num_threads())],
                capture_output=True, text=True, check=True,
            )
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
            print(f"split {rows[-1]}", flush=True)
    print("| env | adapters | env steps/s | rollout s | update s | update share |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        where = ("every layer" if r["lora_layers"] == 0
                 else f"top {r['lora_layers']}" + (" (default)" if r["lora_layers"] == 2 else ""))
        share = r["update_s"] / max(r["rollout_s"] + r["update_s"], 1e-9)
        print(f"| {r['env']} | {where} | {r['sps']} | {r['rollout_s']} | {r['update_s']} "
              f"| {share:.0%} |")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=8192)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--vlm-steps", type=int, default=32)
    ap.add_argument("--vlm-size", default="tiny")
    ap.add_argument("--no-vlm", action="store_true")
    ap.add_argument(
        "--threads", type=int, default=0,
        help="torch threads (0: torch's default); 1 is steadier on a shared machine",
    )
    ap.add_argument("--child", nargs=3, metavar=("MODEL", "SCORING", "STEPS"))
    ap.add_argument("--split", action="store_true", help="rollout vs update time per env")
    ap.add_argument("--split-steps", type=int, default=2048)
    ap.add_argument("--split-child", nargs=3, metavar=("ENV", "LORA_LAYERS", "STEPS"))
    args = ap.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.child:
        print(json.dumps(vlm_child(args.child[0], args.child[1], int(args.child[2]))))
        return
    if args.split_child:
        import contextlib
        import io

        env, layers, steps = args.split_child
        with contextlib.redirect_stdout(io.StringIO()):  # BabyAI's "Sampling rejected"
            row = split_child(env, int(layers), int(steps))
        print(json.dumps(row))
        return
    if args.split:
        rows = split(args.split_steps)
        print(json.dumps({"machine": f"{platform.machine()} {os.cpu_count()} cores",
                          "torch_threads": torch.get_num_threads(), "split": rows}))
        return

    import accelerate  # noqa: F401  (one-time import cost is not PPO throughput)

    ours_sps, base_sps = [], []
    for r in range(args.repeat):
        ours_sps.append(ours(args.steps, args.image_size))
        base_sps.append(cleanrl(args.steps, args.image_size))
        print(f"cnn run {r}: ours {ours_sps[-1]:.0f} steps/s, cleanrl {base_sps[-1]:.0f} steps/s",
              flush=True)
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus",
        "torch_threads": torch.get_num_threads(),
        "cnn": {
            "env": ENV,
            "image_size": args.image_size,
            "steps": args.steps,
            "ours_sps": round(max(ours_sps), 1),
            "cleanrl_sps": round(max(base_sps), 1),
            "ratio": round(max(ours_sps) / max(base_sps), 3),
        },
    }
    if not args.no_vlm:
        result["vlm"] = vlm(args.vlm_steps, args.vlm_size)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
