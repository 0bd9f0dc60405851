"""Scoring throughput: the shared-prefix KV-cache path against one forward per action.

A ~20M-parameter random Idefics v1 (vlmagent.testing.tiny size "20m", 224 px images,
14 px patches) is built in a temp dir and loaded through the normal ``--model DIR``
path as a VLM agent with the paper's LoRA (r=64 on q/k/v everywhere). For each env,
B states come from the env itself (resets and random steps: real descriptions and
images) with the env's own actions (5 MiniGrid macros; FrozenLake has 4). Both paths
run on the same agent, side by side:

- forward: ``agent.action_log_likelihoods`` under ``torch.no_grad`` (a rollout);
- backward: ``agent.policy`` + a PPO-like loss (-log pi(a0) + value^2) + ``backward``.

states/s = B * reps / seconds; the timed batches of the two paths are interleaved,
and torch runs on 1 thread by default, so that other processes on a shared machine
slow both alike. Peak memory is the process's peak resident set size
(Linux ``VmHWM``, reset through ``/proc/self/clear_refs`` before each measurement,
after ``malloc_trim``) minus the resident size at that moment: torch's CPU tensors
are not Python objects, so tracemalloc would not see them.

Run: ``python bench/scoring.py [--states 8] [--reps 3]``; the last line is one JSON
object with speedup_forward, speedup_backward, memory_ratio (full / prefix peak, in
the backward) and the raw figures.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


def _rss_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"no {field} in /proc/self/status")


def _reset_peak() -> int:
    """Give freed memory back, reset the peak RSS, return the current RSS (KiB)."""
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    Path("/proc/self/clear_refs").write_text("5")
    return _rss_kib("VmRSS")


def states_for(env_name: str, n: int, seed: int) -> dict:
    from vlmagent.testing.observations import random_walk

    obs = random_walk(env_name, n, seed)
    return {"image": obs["image"], "text": tuple(obs["text"])}


def measure(agent, obs: dict, backward: bool, reps: int) -> dict:
    """Both paths on the same batch; timed batches interleaved (prefix, full, full,
    prefix, ...) so that load from other processes on a shared machine hits both alike."""
    target = torch.zeros(len(obs["text"]), dtype=torch.long)

    def step(mode: str) -> None:
        agent.scorer.mode = mode
        if backward:
            agent.zero_grad(set_to_none=True)
            logits, values = agent.policy(obs)
            loss = -torch.log_softmax(logits.float(), -1)[torch.arange(len(target)), target].sum()
            (loss + values.pow(2).sum()).backward()
            agent.zero_grad(set_to_none=True)
        else:
            with torch.no_grad():
                agent.action_log_likelihoods(obs)

    modes = ("prefix", "full")
    out: dict = {}
    for mode in modes:
        step(mode)  # warm-up
        base = _reset_peak()
        step(mode)
        out[mode] = {"peak_mib": (_rss_kib("VmHWM") - base) / 1024}
    seconds = dict.fromkeys(modes, 0.0)
    for r in range(reps):
        for mode in modes if r % 2 == 0 else modes[::-1]:
            t0 = time.perf_counter()
            step(mode)
            seconds[mode] += time.perf_counter() - t0
    for mode in modes:
        out[mode]["states_per_s"] = len(target) * reps / seconds[mode]
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--states", type=int, default=8, help="states per batch (B)")
    ap.add_argument("--reps", type=int, default=3, help="timed batches per measurement")
    ap.add_argument("--envs", default="frozenlake,fetch,gotoredballgrey")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (1: steadiest on a shared machine; 0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    from vlmagent.agents.vlm import VLMAgent, VLMConfig
    from vlmagent.envs import action_names
    from vlmagent.testing.tiny import build_tiny_model

    tmp = tempfile.mkdtemp(prefix="vlmagent-bench-")
    model_dir = build_tiny_model("idefics", Path(tmp) / "idefics-20m", size="20m",
                                 image_size=224, patch_size=14)
    results: dict = {}
    n_params = None
    for env_name in args.envs.split(","):
        agent = VLMAgent.from_config(VLMConfig(model=str(model_dir)), action_names(env_name))
        n_params = sum(p.numel() for p in agent.peft_model.parameters())
        obs = states_for(env_name, args.states, seed=0)
        tokens = [len(agent.scorer.encode(obs["image"][:1], obs["text"][:1],
                                          agent.action_names).seqs[0][0])]
        row: dict = {"actions": agent.num_actions, "prompt_tokens": tokens[0]}
        for backward in (False, True):
            tag = "backward" if backward else "forward"
            both = measure(agent, obs, backward, args.reps)
            for mode in ("prefix", "full"):
                row[f"{mode}_{tag}"] = both[mode]
                print(f"{env_name:16s} {tag:8s} {mode:6s} {both[mode]['states_per_s']:8.2f} "
                      f"states/s  peak +{both[mode]['peak_mib']:7.1f} MiB", flush=True)
        row["speedup_forward"] = (row["prefix_forward"]["states_per_s"]
                                  / row["full_forward"]["states_per_s"])
        row["speedup_backward"] = (row["prefix_backward"]["states_per_s"]
                                   / row["full_backward"]["states_per_s"])
        row["memory_ratio"] = (row["full_backward"]["peak_mib"]
                               / max(row["prefix_backward"]["peak_mib"], 1e-9))
        results[env_name] = row
        del agent

    def geo(key: str) -> float:
        return float(np.exp(np.mean([np.log(r[key]) for r in results.values()])))

    summary = {
        "speedup_forward": geo("speedup_forward"),
        "speedup_backward": geo("speedup_backward"),
        "memory_ratio": geo("memory_ratio"),
        "aggregate": "geometric mean over envs",
        "memory": "peak RSS growth (VmHWM after reset) during the timed batches, MiB",
        "model_params": n_params,
        "states": args.states,
        "reps": args.reps,
        "threads": torch.get_num_threads(),
        "dtype": "float32",
        "machine": platform.processor() or platform.machine(),
        "envs": results,
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
