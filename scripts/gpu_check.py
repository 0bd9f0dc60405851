"""The CUDA paths in minutes: one prepared check for a machine with a GPU.

    python scripts/gpu_check.py                 # every check, one JSON line each + a summary
    python scripts/gpu_check.py --quick         # skip the ~1B-parameter throughput check

Nothing is downloaded: the models are built locally from configs, as the tests do
(``vlmagent.testing.tiny``), and loaded through the same ``--model DIR`` path as hub
models. Checks:

- ``family/<name>/<bf16|4bit>``: each supported family loads on ``cuda`` in bf16 and in
  4-bit NF4 (dims large enough for the bitsandbytes kernels); prefix and full scoring
  agree (max |difference| of the action log-likelihoods, bf16 tolerance stated in the
  line); the LoRA gradients after a no-grad rollout forward are finite and not all zero.
- ``generate/<name>/<bf16|4bit>``: the generating policy (``--policy generate``) of each
  family writes a few tokens with ``generate`` on ``cuda``; the sampler's log-probabilities
  agree with the teacher-forced ones (per written token, bf16 tolerance stated in the
  line), and the LoRA gradients of the teacher-forced log-probability are finite and not
  all zero.
- ``ppo``: two PPO updates of the tiny Idefics v1 model in 4-bit, a checkpoint, a resume
  to a third update, an evaluation of the final checkpoint.
- ``throughput``: VLM-PPO steps/s and peak GPU memory (``torch.cuda.max_memory_allocated``)
  of a random-weight Idefics v1 model of about 1B parameters with the real idefics-9b
  layout (gated cross-attention every layer group, perceiver resampler), prefix vs full
  scoring side by side, next to ``--dry-run``'s estimate of the peak for the run's
  minibatch (``dry_run_estimate_mb``, ``estimate_over_measured``).
- ``accelerate``: ``accelerate launch --num_processes 1 -m vlmagent train`` for a few updates.

Exit 0 only if every check passes; without CUDA one line says so and the exit code is 2.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

#: Summed log-likelihoods of a few action tokens, prefix vs full scoring, in bf16: the two
#: paths run different kernels (one packed row vs one row per action), so they agree to
#: bf16 rounding of the hidden states, not bit for bit. fp32 agrees to 1e-5 (tests).
BF16_TOLERANCE = 0.15
FP32_TOLERANCE = 1e-4
ENV = "fetch"


def emit(row: dict[str, Any]) -> dict[str, Any]:
    print(json.dumps(row), flush=True)
    return row


def run_check(name: str, fn, *args: Any) -> dict[str, Any]:
    """Run one check; its row, with ``ok`` and the seconds it took (a crash is a failure)."""
    import torch

    t0 = time.perf_counter()
    if torch.cuda.is_available():
        torch.cuda.reset_peak_memory_stats()
    try:
        row = {"check": name, **fn(*args)}
    except Exception as exc:  # noqa: BLE001  (a check that crashes has failed; say how)
        row = {"check": name, "ok": False, "error": f"{type(exc).__name__}: {exc}",
               "trace": traceback.format_exc(limit=4).splitlines()[-4:]}
    row["seconds"] = round(time.perf_counter() - t0, 1)
    return emit(row)


def sample_obs(n: int = 4, seed: int = 0) -> dict[str, Any]:
    from vlmagent.testing.observations import random_walk

    return random_walk(ENV, n, seed)


#: ``--device cpu`` runs the same checks in fp32 without 4-bit (to keep the script
#: working where there is no GPU; the tests do this); the real check is on ``cuda``.
DEVICE = {"name": "cuda"}


def build_agent(model_dir: Path, quantize: str, **extra: Any):
    from vlmagent import runs

    cpu = DEVICE["name"] == "cpu"
    opts = {"model": str(model_dir), "device": DEVICE["name"],
            "dtype": "fp32" if cpu else "bf16", "quantize": "none" if cpu else quantize,
            "lora_r": 8, **extra}
    with contextlib.redirect_stdout(io.StringIO()):
        return runs.build_agent("vlm", ENV, {}, runs.agent_options("vlm", "default", opts), 0)


def check_family(model_dir: Path, quantize: str) -> dict[str, Any]:
    import torch

    agent = build_agent(model_dir, quantize)
    obs = sample_obs()
    scorer = agent.scorer
    with torch.no_grad():
        scorer.mode = "prefix"
        prefix = agent.action_log_likelihoods(obs).float()
        scorer.mode = "full"
        full = agent.action_log_likelihoods(obs).float()
        scorer.mode = "prefix"
        actions, _, _ = agent.act(obs)  # the rollout's no-grad forward
    logprob, _, value, _ = agent.evaluate_full(obs, actions)
    (logprob.sum() + value.sum()).backward()
    grads = [p.grad for p in agent.trainable_groups()["policy"] if p.grad is not None]
    finite = all(torch.isfinite(g).all() for g in grads)
    nonzero = any(g.abs().sum() > 0 for g in grads)
    diff = float((prefix - full).abs().max())
    tolerance = FP32_TOLERANCE if DEVICE["name"] == "cpu" else BF16_TOLERANCE
    return {
        "ok": bool(diff <= tolerance and grads and finite and nonzero
                   and torch.isfinite(prefix).all()),
        "max_abs_prefix_minus_full": diff, "tolerance": tolerance,
        "lora_grads": len(grads), "grads_finite": bool(finite), "grads_nonzero": bool(nonzero),
        "peak_gpu_mb": _peak_mb(),
    }


#: Per written token, the sampler's log-probability (generate: KV cache, left padding)
#: against teacher forcing (one packed forward), in bf16; fp32 agrees to 1e-4 (tests).
GEN_BF16_TOLERANCE_PER_TOKEN = 0.1


def check_generate(model_dir: Path, quantize: str) -> dict[str, Any]:
    import torch

    agent = build_agent(model_dir, quantize, policy="generate", max_new_tokens=8)
    obs = sample_obs()
    torch.manual_seed(0)
    d = agent.decide(obs)
    sampled = torch.tensor([s.sampler_logprob for s in d.samples])
    tokens = torch.tensor([len(s.tokens) for s in d.samples])
    per_token = float(((d.logprobs.double() - sampled.double()).abs() / tokens).max())
    logprob, _, value, _ = agent.evaluate_full(obs, d.actions, d.samples)
    (logprob.sum() + value.sum()).backward()
    grads = [p.grad for p in agent.trainable_groups()["policy"] if p.grad is not None]
    finite = all(torch.isfinite(g).all() for g in grads)
    nonzero = any(g.abs().sum() > 0 for g in grads)
    tolerance = FP32_TOLERANCE if DEVICE["name"] == "cpu" else GEN_BF16_TOLERANCE_PER_TOKEN
    return {
        "ok": bool(per_token <= tolerance and grads and finite and nonzero),
        "max_abs_sampler_minus_teacher_per_token": per_token, "tolerance": tolerance,
        "tokens_written": tokens.tolist(),
        "invalid": int(d.invalid.sum()), "lora_grads": len(grads),
        "grads_finite": bool(finite), "grads_nonzero": bool(nonzero), "peak_gpu_mb": _peak_mb(),
    }


def _peak_mb() -> float | None:
    import torch

    if DEVICE["name"] == "cpu":
        return None
    return round(torch.cuda.max_memory_allocated() / 2**20, 1)


def check_ppo(model_dir: Path, work: Path) -> dict[str, Any]:
    from dataclasses import replace

    from vlmagent.checkpoint import rebuild_agent
    from vlmagent.evaluate import evaluate
    from vlmagent.ppo.config import preset
    from vlmagent.ppo.trainer import resume, train
    from vlmagent.rundir import RunDir

    agent = build_agent(model_dir, "4bit")
    config = replace(preset("default", "vlm"), num_envs=2, num_steps=8, total_steps=32,
                     num_minibatches=2, checkpoint_every=16, final_eval_episodes=0)
    run = work / "ppo-run"
    with contextlib.redirect_stdout(io.StringIO()):
        first = train(agent, ENV, config, run)
        done = resume(run, total_steps=48)
        stats = evaluate(rebuild_agent(RunDir(run).final), ENV, episodes=2, seed=0)
    lines = RunDir(run).metrics.read_text().splitlines()
    return {"ok": first.status == "completed" and done.global_step == 48 and len(lines) == 3
            and stats.episodes == 2,
            "updates": len(lines), "eval_mean_return": stats.mean_return}


def check_throughput(work: Path) -> dict[str, Any]:
    from dataclasses import replace

    import torch

    from vlmagent.ppo.config import preset
    from vlmagent.ppo.trainer import train
    from vlmagent.testing.tiny import TinySize, build_tiny_model

    # idefics-9b's layout (LLaMA decoder with gated cross-attention, CLIP-style vision
    # tower, perceiver resampler) at about 1B parameters, random weights.
    model_dir = build_tiny_model("idefics", work / "idefics-1b", size=TinySize(
        hidden=2048, layers=8, heads=16, intermediate=5504, vocab_size=2048),
        image_size=224, patch_size=14)
    rows = {}
    for mode in ("prefix", "full"):
        agent = build_agent(model_dir, "4bit", scoring=mode, lora_r=64)
        config = replace(preset("default", "vlm"), num_envs=4, num_steps=8, total_steps=96,
                         num_minibatches=4, final_eval_episodes=0)
        torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            train(agent, ENV, config, work / f"tp-{mode}")
        seconds = time.perf_counter() - t0
        rows[mode] = {"steps_per_s": round(96 / seconds, 2),
                      "peak_gpu_mb": _peak_mb(),
                      "params": sum(p.numel() for p in agent.parameters())}
        estimate = _dry_run_estimate(model_dir, mode, config)
        if estimate is not None:
            rows[mode]["dry_run_estimate_mb"] = round(estimate / 2**20, 1)
            peak = rows[mode]["peak_gpu_mb"]
            if peak:
                rows[mode]["estimate_over_measured"] = round(estimate / 2**20 / peak, 2)
        del agent
        torch.cuda.empty_cache()
    return {"ok": True, **rows,
            "prefix_speedup": round(rows["prefix"]["steps_per_s"] / rows["full"]["steps_per_s"],
                                    2)}


def _dry_run_estimate(model_dir: Path, mode: str, config: Any) -> float | None:
    from vlmagent.agents.dry_run import dry_run_report
    from vlmagent.agents.vlm import VLMConfig
    from vlmagent.envs import action_names

    # The same minibatch as the run it is compared with (one minibatch's forward and
    # backward is the peak of an update).
    report = dry_run_report(VLMConfig(model=str(model_dir), scoring=mode, device="cuda",
                                      dtype="bf16", quantize="4bit", lora_r=64),
                            len(action_names(ENV)), env=ENV,
                            minibatch_size=config.batch_size // config.num_minibatches)
    return report.get("peak_train_bytes")


def check_accelerate(model_dir: Path, work: Path) -> dict[str, Any]:
    from vlmagent.rundir import RunDir

    out = work / "acc-run"
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--num_processes", "1",
           *(["--cpu"] if DEVICE["name"] == "cpu" else []), "-m", "vlmagent", "train",
           "--env", ENV, "--model", str(model_dir), "--total-steps", "32", "--num-envs", "2",
           "--num-steps", "8", "--num-minibatches", "2", "--final-eval-episodes", "0",
           "--out", str(out), "--json"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180,
                          env={**os.environ, "HF_HUB_OFFLINE": "1"})
    ok = proc.returncode == 0 and RunDir(out).final.is_dir()
    row: dict[str, Any] = {"ok": ok, "returncode": proc.returncode}
    if not ok:
        row["stderr_tail"] = proc.stderr[-800:]
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip the 1B throughput check")
    parser.add_argument("--families", default="", help="comma-separated (default: all)")
    parser.add_argument("--device", choices=("cuda", "cpu"), default="cuda",
                        help="cpu: the same checks in fp32, to test this script")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    DEVICE["name"] = args.device
    if args.device == "cuda" and not torch.cuda.is_available():
        print("gpu_check: no CUDA device here; run this on a machine with a GPU")
        return 2
    from vlmagent.testing.tiny import TINY_FAMILIES, TinySize, build_tiny_model

    families = [f for f in (args.families.split(",") if args.families else TINY_FAMILIES)
                if f]
    rows = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="vlmagent-gpu-check-") as tmp:
        work = Path(tmp)
        size = TinySize(hidden=256, layers=2, heads=4, intermediate=512, vocab_size=1024)
        dirs = {}
        for family in families:
            dirs[family] = build_tiny_model(family, work / family, size=size)
            for quantize in ("none", "4bit") if args.device == "cuda" else ("none",):
                label = "bf16" if quantize == "none" else "4bit"
                rows.append(run_check(f"family/{family}/{label}", check_family, dirs[family],
                                      quantize))
                rows.append(run_check(f"generate/{family}/{label}", check_generate,
                                      dirs[family], quantize))
        idefics = dirs.get("idefics") or build_tiny_model("idefics", work / "idefics",
                                                          size=size)
        rows.append(run_check("ppo", check_ppo, idefics, work))
        rows.append(run_check("accelerate", check_accelerate, idefics, work))
        if not args.quick:
            rows.append(run_check("throughput", check_throughput, work))
    failed = [r["check"] for r in rows if not r.get("ok")]
    emit({"summary": True, "ok": not failed, "checks": len(rows), "failed": failed,
          "seconds": round(time.perf_counter() - t0, 1),
          "device": torch.cuda.get_device_name() if args.device == "cuda" else "cpu",
          "torch": torch.__version__})
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
