"""Env steps per second of the two VLM policies, side by side: ``score`` (Eq. 1, one packed
forward per state) against ``generate`` (the model writes up to ``--max-new-tokens`` tokens
per step with the KV cache, then the written tokens are teacher-forced for PPO's
log-probabilities and the value).

For each model (the bundled ``vlmagent-tiny`` and a tiny random Qwen2.5-VL built in a temp
dir, loaded through the normal ``--model DIR`` path), both agents play PPO rollouts
(:func:`vlmagent.ppo.rollout.collect_rollout`: ``--num-envs`` envs x ``--num-steps`` steps,
agent.decide + the vector env's step) on the same env and seeds; the timed rollouts of
the two policies alternate, ``--reps`` each, and the median counts. The mean number of
tokens written per step is reported beside it: a step costs about that many decoding
steps, and a model that answers in fewer tokens stops earlier. torch runs on one thread
by default.

Run: ``python bench/generate.py [--env fetch] [--max-new-tokens 32]``; the last line is
one JSON object with, per model, steps/s of each policy and ``slowdown`` (score / generate).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time

import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


def rollout_rate(agent, env: str, num_envs: int, num_steps: int, seed: int
                 ) -> tuple[float, float]:
    """Env steps/s of one rollout from fresh envs (seeded: the same states for both), and
    the mean tokens written per step (0 for the scoring policy)."""
    from vlmagent.envs import make_vec_env
    from vlmagent.ppo.rollout import EnvRunner, collect_rollout

    runner = EnvRunner(make_vec_env(env, num_envs), [seed + i for i in range(num_envs)])
    torch.manual_seed(seed)
    start = time.perf_counter()
    rollout = collect_rollout(agent, runner, num_steps)
    seconds = time.perf_counter() - start
    runner.close()
    written = [len(s.tokens) for row in rollout.samples or [] for s in row]
    return num_envs * num_steps / seconds, statistics.mean(written) if written else 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="fetch")
    parser.add_argument("--num-envs", type=int, default=4)
    parser.add_argument("--num-steps", type=int, default=4)
    parser.add_argument("--max-new-tokens", type=int, default=32)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from vlmagent.agents import make_agent
    from vlmagent.testing.tiny import build_tiny_model

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        models = {"vlmagent-tiny (bundled)": "tiny",
                  "tiny qwen2_5_vl (random)": str(build_tiny_model("qwen2_5_vl", tmp + "/q"))}
        for name, model in models.items():
            agents = {policy: make_agent("vlm", env=args.env, model=model, policy=policy,
                                         max_new_tokens=args.max_new_tokens)
                      for policy in ("score", "generate")}
            rates: dict[str, list[float]] = {p: [] for p in agents}
            tokens: list[float] = []
            for agent in agents.values():  # warm-up (first calls allocate)
                rollout_rate(agent, args.env, args.num_envs, 1, seed=99)
            for rep in range(args.reps):
                for policy, agent in agents.items():
                    rate, written = rollout_rate(agent, args.env, args.num_envs,
                                                 args.num_steps, seed=rep)
                    rates[policy].append(rate)
                    if policy == "generate":
                        tokens.append(written)
            score, generate = (statistics.median(rates[p]) for p in ("score", "generate"))
            results[name] = {"score_steps_per_s": round(score, 2),
                             "generate_steps_per_s": round(generate, 2),
                             "slowdown": round(score / generate, 1),
                             "tokens_per_step": round(statistics.mean(tokens), 1)}
            print(f"{name}: score {score:.2f} env steps/s, generate {generate:.2f} "
                  f"({statistics.mean(tokens):.1f} tokens written per step), "
                  f"{score / generate:.1f}x slower")
    print(json.dumps({"env": args.env, "num_envs": args.num_envs,
                      "max_new_tokens": args.max_new_tokens, "threads": args.threads,
                      "machine": f"{platform.machine()} {os.cpu_count()} cores",
                      "models": results}))


if __name__ == "__main__":
    main()
