"""The PPO training loop, for every agent behind the :class:`~vlmagent.agents.base.Agent`
interface (it never looks at the agent's type).

:func:`ppo_iteration` is one PPO iteration as in CleanRL's ``ppo.py`` (rollout, GAE,
epochs x minibatches of the clipped loss in :func:`ppo_update`); :func:`train_loop` runs
it with metrics, evaluation and checkpoints around it. Deviations from vanilla PPO (and from
CleanRL):

1. **Truncation** (a time limit) ends the return like termination by default
   (CleanRL), because here the time limit is part of the task; with
   ``bootstrap_truncation`` it is bootstrapped from the value of the final observation
   (SB3); see :mod:`vlmagent.ppo.gae`.
2. **Autoreset steps are dropped.** Gymnasium 1.x vector envs reset on the step after a
   done; that step (action ignored, reward 0) is not a transition and is excluded from
   every loss, from advantage normalization and from explained variance. Minibatches
   are drawn from the real transitions only, so their sizes can differ by a few samples.
3. **Two learning rates**: the agent's "policy" group (LoRA adapters, CNN trunk+actor)
   and its "value" group (value head, critic) are separate Adam parameter groups, both
   annealed linearly when ``anneal_lr``.
4. **Gradient accumulation** as Accelerate does it (the paper's code): the gradients of
   ``grad_accum`` consecutive minibatches are averaged (each minibatch loss divided by
   the group's size) before one optimizer step, so an epoch takes
   ``ceil(num_minibatches / grad_accum)`` steps. Advantages are still normalized per
   minibatch.
5. **Several processes** (``accelerate launch`` / ``torchrun``): each rank runs its own
   agent copy on its own envs (seeds offset by rank); the gradients are averaged over
   ranks weighted by each rank's number of samples (exactly the gradient of the global
   minibatch mean), before clipping. Advantage normalization stays per rank and
   minibatch. Trainable parameters are broadcast from rank 0 at the start. Metrics,
   evaluations and checkpoints come from rank 0; episode statistics gather all ranks.
6. **Metrics** are means over all minibatches of the update (CleanRL logs the last one);
   ``kl`` is the exact KL(rollout policy || current policy) over every action (the
   rollout keeps every action's log-probability), next to PPO's sampled ``approx_kl``.
7. **Exact resume**: checkpoints carry optimizer/scheduler state, every RNG state and the
   envs' replay state (:class:`~vlmagent.ppo.rollout.EnvRunner`), so on the CPU a
   resumed run writes the same ``metrics.jsonl`` lines (``sps`` aside) as one that was
   never stopped. Stopping: Ctrl-C or SIGTERM (or ``on_update`` raising
   KeyboardInterrupt) sets a flag that the loop reads between updates; the run saves the
   update it just finished as ``checkpoints/step-N/`` and returns ``"interrupted"`` (the
   CLI exits 130). A second signal stops at once, keeping the last checkpoint. The files
   and checkpoints are written by :mod:`vlmagent.ppo.runio`, which also holds the run
   folder's lock (one writer at a time).

8. **A KL trust region** on the full action distribution: ``kl_coef`` adds
   ``kl_coef * KL(rollout policy || current policy)`` to the loss, and ``max_kl`` stops
   the update (its remaining minibatches and epochs, the current step not taken) as
   soon as a minibatch's policy has moved further than that from the rollout's (SB3 stops
   on its sampled estimate; one destructive step of a small LoRA model can undo a run).

The agent stays in ``train()`` mode for rollouts too (the bitsandbytes 4-bit trap in
PLATFORM.md); rollouts run under ``torch.no_grad`` via ``agent.act``.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import random
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlmagent import __version__, threads
from vlmagent.agents.base import Agent
from vlmagent.checkpoint import agent_from_description, latest_checkpoint, rebuild_agent
from vlmagent.errors import VlmAgentError
from vlmagent.evaluate import success_rate
from vlmagent.fileio import json_safe, write_text_atomic
from vlmagent.ppo.advantages import Advantages
from vlmagent.ppo.config import PPOConfig
from vlmagent.ppo.loss import (
    entropy_loss,
    explained_variance,
    normalize_advantages,
    policy_loss,
    value_loss,
)
from vlmagent.ppo.rollout import (
    EnvRunner,
    EpisodeRunner,
    Rollout,
    collect_episodes,
    collect_rollout,
)
from vlmagent.ppo.runio import (
    STATE_VERSION,
    Checkpoints,
    RunLock,
    RunWriter,
    StopSignals,
    clean_stale_temporaries,
)

#: metrics.jsonl keys that depend on wall-clock time or on the machine's load (differ
#: between identical runs): steps/s, and the torch thread count (:mod:`vlmagent.threads`).
TIMING_KEYS = ("sps", "elapsed_s", "threads")
#: Episodes of the closing held-out evaluation that ``train --html`` shows step by step.
HTML_EPISODES = 5
#: TensorBoard tags, CleanRL's names.
TB_TAGS = {
    "mean_return": "charts/episodic_return",
    "mean_length": "charts/episodic_length",
    "success_rate": "charts/success_rate",
    "lr": "charts/learning_rate",
    "value_lr": "charts/value_learning_rate",
    "sps": "charts/SPS",
    "policy_loss": "losses/policy_loss",
    "value_loss": "losses/value_loss",
    "entropy": "losses/entropy",
    "approx_kl": "losses/approx_kl",
    "old_approx_kl": "losses/old_approx_kl",
    "clipfrac": "losses/clipfrac",
    "explained_variance": "losses/explained_variance",
    "kl": "losses/kl",
    "grad_norm": "losses/grad_norm",
}


@dataclass(frozen=True)
class TrainResult:
    """How a training call ended."""

    status: str
    """``"completed"`` or ``"interrupted"``."""
    global_step: int
    out_dir: Path
    checkpoint: Path
    """``final/`` when completed, the ``checkpoints/step-N/`` written on interrupt."""
    last_metrics: dict[str, Any] | None = None
    heldout: dict[str, Any] | None = None
    """The final policy against the starting policy on held-out episodes
    (:meth:`vlmagent.heldout.HeldOut.to_dict`; also ``heldout.json``), when evaluated."""
    html: Path | None = None
    """The episode page of the final policy's held-out episodes, when asked for."""

    @property
    def interrupted(self) -> bool:
        return self.status == "interrupted"

    @property
    def message(self) -> str:
        if self.interrupted:
            return (
                f"interrupted at step {self.global_step}; "
                f"resume with vlmagent train --resume {self.out_dir}"
            )
        done = f"trained {self.global_step} steps; final checkpoint in {self.checkpoint}"
        if self.heldout is not None:
            done += "\n" + self.heldout["summary"]
        if self.html is not None:
            done += f"\nepisodes step by step: {self.html}"
        return done


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU and CUDA) global RNGs."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def make_accelerator() -> Any:
    """An ``accelerate.Accelerator`` for this process (``cpu=True`` without CUDA, which is
    what makes ``accelerate launch --multi_gpu`` / ``torchrun`` use gloo on the CPU)."""
    from accelerate import Accelerator

    return Accelerator(cpu=not torch.cuda.is_available())


# --------------------------------------------------------------------------- state


def _numpy_rng_state() -> list[Any]:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return [name, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)]


def _set_numpy_rng_state(state: list[Any]) -> None:
    name, keys, pos, has_gauss, cached = state
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))


def _rank_state(runner: EnvRunner | EpisodeRunner, perm_rng: np.random.Generator) -> dict[str, Any]:
    """Everything one process owns: RNGs and its envs."""
    return {
        "torch_rng": torch.get_rng_state(),
        "numpy_rng": _numpy_rng_state(),
        "python_rng": random.getstate(),
        "perm_rng": copy.deepcopy(perm_rng.bit_generator.state),
        "envs": runner.state_dict(),
    }


def _load_rank_state(
    state: dict[str, Any], runner: EnvRunner | EpisodeRunner, perm_rng: np.random.Generator
) -> None:
    runner.load_state_dict(state["envs"])
    torch.set_rng_state(state["torch_rng"])
    _set_numpy_rng_state(state["numpy_rng"])
    random.setstate(state["python_rng"])
    perm_rng.bit_generator.state = state["perm_rng"]


# --------------------------------------------------------------------------- update


def rollout_advantages(rollout: Rollout, config: PPOConfig) -> Advantages:
    """The advantages of a rollout or episode batch by ``config.advantage``
    (:data:`vlmagent.ppo.advantages.ESTIMATORS`; GAE: a timeout ends the return unless
    ``config.bootstrap_truncation``, deviation 1)."""
    return config.estimator.compute(rollout, config)


def exact_kl(old_log_probs: torch.Tensor, new_log_probs: torch.Tensor) -> torch.Tensor:
    """Mean over states of KL(old || new) of the full action distributions, (B, A) each.

    Exact, not PPO's sampled estimate: every action's probability is known, so the
    update can see how far the whole policy moved, also on the actions not taken.
    """
    p_old = old_log_probs.exp()
    return (p_old * (old_log_probs - new_log_probs)).sum(-1).mean()


def _flatten(x: torch.Tensor) -> torch.Tensor:
    return x.reshape(-1)  # (T, N) -> (T * N,)


def _sync_gradients(params: list[torch.nn.Parameter], n_local: int, world: int) -> int:
    """Average gradients over processes, weighted by sample counts; returns the total."""
    if world == 1:
        return n_local
    import torch.distributed as dist

    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.detach().reshape(-1).float() * n_local for g in grads])
    flat = torch.cat([flat, torch.tensor([float(n_local)], device=flat.device)])
    dist.all_reduce(flat)
    total = int(flat[-1].item())
    flat = flat[:-1] / max(total, 1)
    offset = 0
    for p in params:
        size = p.numel()
        p.grad = flat[offset : offset + size].view_as(p).to(p.dtype)
        offset += size
    return total


def _all_reduce_sum(values: torch.Tensor, world: int) -> torch.Tensor:
    """Sum a small CPU tensor over processes (through the GPU when the backend is NCCL,
    which reduces CUDA tensors only); returned on the CPU."""
    if world == 1:
        return values
    import torch.distributed as dist

    device = (torch.device("cuda", torch.cuda.current_device())
              if dist.get_backend() == "nccl" else torch.device("cpu"))
    values = values.to(device, copy=True)
    dist.all_reduce(values)
    return values.cpu()


class NonFiniteUpdate(Exception):
    """A minibatch's loss or gradient was NaN/inf; its step was not taken."""

    def __init__(self, grad_norm: float) -> None:
        super().__init__(f"gradient norm {grad_norm}")
        self.grad_norm = grad_norm


def ppo_update(
    agent: Agent,
    optimizer: torch.optim.Optimizer | None,
    params: list[torch.nn.Parameter],
    rollout: Rollout,
    adv: Advantages,
    config: PPOConfig,
    perm_rng: np.random.Generator,
    world: int = 1,
) -> dict[str, float]:
    """``update_epochs`` passes of minibatch PPO over one rollout; returns mean losses.

    Samples that weigh 0 (a group estimator's groups without signal) leave the update; when
    no sample with a non-zero advantage is left on any process, no step is taken
    (``skipped`` = 1): an Adam step on an entropy-only gradient is as large as any other.
    """
    device = agent.device
    critic = config.estimator.needs_critic
    b_valid = _flatten(rollout.valid).numpy()
    b_weights = None if adv.weights is None else _flatten(adv.weights).to(device)
    if b_weights is not None:
        b_valid = b_valid & (_flatten(adv.weights) > 0).numpy()
    b_inds = np.flatnonzero(b_valid)  # real transitions only (deviation 2)
    b_actions = _flatten(rollout.actions).to(device)
    b_logprobs = _flatten(rollout.logprobs).to(device)
    b_values = _flatten(rollout.values).to(device)
    b_advantages = _flatten(adv.advantages).to(device)
    b_returns = _flatten(adv.returns).to(device)
    signal = float((b_advantages[torch.as_tensor(b_inds, dtype=torch.long)] != 0).sum())
    if float(_all_reduce_sum(torch.tensor([signal]), world)[0]) == 0:
        return _update_stats(None, 0, rollout, adv, critic, [], world, skipped=True)
    normalize = config.norm_adv and not config.estimator.normalized
    per_minibatch = normalize and config.norm_adv_scope == "minibatch"
    if normalize and not per_minibatch:
        # Over the rollout's real transitions, once (autoreset steps stay 0 and unused).
        b_advantages = b_advantages.clone()
        b_advantages[b_inds] = normalize_advantages(b_advantages[b_inds])

    b_old_all = None  # (T * N, A) every action's log-probability at rollout time
    if rollout.action_log_probs is not None:
        b_old_all = rollout.action_log_probs.reshape(-1, rollout.action_log_probs.shape[-1])
        b_old_all = b_old_all.to(device)

    keys = _LOSS_KEYS
    sums = dict.fromkeys(keys, 0.0)
    samples = 0
    grad_norms: list[float] = []
    stopped = False  # max_kl reached: the rest of the update is skipped (deviation 8)
    for _epoch in range(config.update_epochs):
        if stopped:
            break
        perm = perm_rng.permutation(b_inds)
        epoch_kl = torch.zeros(2)  # (sum of approx_kl * n, n)
        minibatches = np.array_split(perm, config.num_minibatches)
        # Consecutive groups of grad_accum minibatches share one optimizer step.
        groups = [minibatches[i : i + config.grad_accum]
                  for i in range(0, len(minibatches), config.grad_accum)]
        for group in groups:
            if optimizer is not None:
                optimizer.zero_grad(set_to_none=True)
            for mb_inds in group:
                threads.adapt()
                n = len(mb_inds)
                kl = torch.zeros((), device=device)
                if n:
                    newlogprob, entropy, newvalue, new_all = agent.evaluate_full(
                        rollout.flat_obs(mb_inds), b_actions[mb_inds]
                    )
                    if b_old_all is not None:
                        kl = exact_kl(b_old_all[mb_inds], new_all)
                if config.max_kl is not None:
                    # Every rank decides together (no rank may skip a collective).
                    over = float(float(kl.detach()) > config.max_kl)
                    if float(_all_reduce_sum(torch.tensor([over]), world)[0]) > 0:
                        stopped = True
                        break
                if n == 0:
                    continue
                mb_advantages = b_advantages[mb_inds]
                if per_minibatch:
                    mb_advantages = normalize_advantages(mb_advantages)
                mb_weights = None if b_weights is None else b_weights[mb_inds]
                pg = policy_loss(newlogprob, b_logprobs[mb_inds], mb_advantages, config.clip_coef,
                                 mb_weights)
                ent = entropy_loss(entropy, mb_weights)
                loss = pg.pg_loss - config.ent_coef * ent
                v_loss = torch.full((), float("nan"))
                if critic:
                    v_loss = value_loss(
                        newvalue, b_values[mb_inds], b_returns[mb_inds], config.clip_coef,
                        config.clip_vloss,
                    )
                    loss = loss + config.vf_coef * v_loss
                if config.kl_coef:
                    loss = loss + config.kl_coef * kl
                if loss.requires_grad:
                    (loss / len(group)).backward()
                for key, value in zip(
                    keys,
                    (pg.pg_loss, v_loss, ent, pg.approx_kl, pg.old_approx_kl, pg.clipfrac, kl),
                    strict=True,
                ):
                    sums[key] += float(value.detach()) * n
                samples += n
                epoch_kl += torch.tensor([float(pg.approx_kl) * n, n])
            if stopped:
                break
            if optimizer is not None:
                # Every rank reaches this once per group, even with no samples.
                _sync_gradients(params, sum(len(mb) for mb in group), world)
                if config.clip_per_group:
                    norms = [torch.nn.utils.clip_grad_norm_(g["params"], config.max_grad_norm)
                             for g in optimizer.param_groups]
                    grad_norm = torch.linalg.vector_norm(torch.stack(norms))
                else:
                    grad_norm = torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
                if not torch.isfinite(grad_norm):  # the same on every rank (synced)
                    raise NonFiniteUpdate(float(grad_norm))
                grad_norms.append(float(grad_norm))
                optimizer.step()
        if config.target_kl is not None:
            kl_sum, kl_n = _all_reduce_sum(epoch_kl, world).tolist()
            if kl_n and kl_sum / kl_n > config.target_kl:
                break

    return _update_stats(sums, samples, rollout, adv, critic, grad_norms, world)


_LOSS_KEYS = ("policy_loss", "value_loss", "entropy", "approx_kl", "old_approx_kl", "clipfrac",
              "kl")


def _update_stats(sums: dict[str, float] | None, samples: int, rollout: Rollout,
                  adv: Advantages, critic: bool, grad_norms: list[float], world: int,
                  skipped: bool = False) -> dict[str, Any]:
    """An update's metrics: loss means over every sample of every rank, explained variance
    (with a critic), gradient norm, and the estimator's own metrics."""
    sums = sums if sums is not None else dict.fromkeys(_LOSS_KEYS, 0.0)
    totals = _all_reduce_sum(
        torch.tensor([*sums.values(), float(samples)], dtype=torch.float64), world
    )
    n_total = float(totals[-1])
    stats: dict[str, Any] = {
        k: (float(v) / n_total if n_total else float("nan"))
        for k, v in zip(_LOSS_KEYS, totals[:-1], strict=True)
    }
    ev = float("nan")
    if critic:
        valid = rollout.valid.flatten()
        ev = explained_variance(_flatten(rollout.values)[valid], _flatten(adv.returns)[valid])
    ev_sum = _all_reduce_sum(
        torch.tensor([0.0 if math.isnan(ev) else ev, 0.0 if math.isnan(ev) else 1.0]), world
    )
    stats["value_loss"] = stats["value_loss"] if critic else float("nan")
    stats["explained_variance"] = float(ev_sum[0] / ev_sum[1]) if ev_sum[1] else float("nan")
    stats["grad_norm"] = float(np.mean(grad_norms)) if grad_norms else float("nan")
    stats["skipped"] = int(skipped)
    for key, value in adv.metrics.items():  # means over ranks
        stats[key] = float(_all_reduce_sum(torch.tensor([value]), world)[0]) / world
    return stats


# --------------------------------------------------------------------------- loop


def _episode_stats(episodes: list[tuple[float, int]]) -> dict[str, float]:
    if not episodes:
        nan = float("nan")
        return {"mean_return": nan, "std_return": nan, "success_rate": nan, "mean_length": nan}
    rets = np.array([r for r, _ in episodes], dtype=np.float64)
    lens = np.array([n for _, n in episodes], dtype=np.float64)
    return {
        "mean_return": float(rets.mean()),
        "std_return": float(rets.std()),
        "success_rate": success_rate(rets),
        "mean_length": float(lens.mean()),
    }


def _gather(obj: list[Any], world: int) -> list[Any]:
    if world == 1:
        return list(obj)
    from accelerate.utils import gather_object

    return list(gather_object(obj))


def _group_lr(optimizer: torch.optim.Optimizer | None, name: str, default: float) -> float:
    """The current learning rate of a named group (the configured one if it has none)."""
    if optimizer is None:
        return default
    return next((g["lr"] for g in optimizer.param_groups if g["name"] == name), default)


def _crossed(step: int, prev: int, every: int) -> bool:
    return every > 0 and step // every > prev // every


def _final_vs_start(agent: Agent, env_name: str, config: PPOConfig,
                    env_options: dict[str, Any], out_dir: Path,
                    html: Path | None = None) -> dict[str, Any]:
    """Compare the final policy with the starting one on held-out episodes (heldout.json);
    with ``html``, also write the final policy's first :data:`HTML_EPISODES` episodes there
    as an episode page (:mod:`vlmagent.viewer`)."""
    from vlmagent.heldout import final_vs_start

    held = final_vs_start(agent, env_name, episodes=config.final_eval_episodes,
                          seed=config.eval_seed, greedy=config.eval_greedy,
                          env_options=env_options, record=HTML_EPISODES if html else 0)
    agent.train()
    if html is not None:
        from vlmagent.viewer import write_episode_report

        write_episode_report(html, held.final.records, agent,
                             title=f"{env_name}: {agent.kind} after {config.total_steps} steps",
                             meta={"run": str(out_dir), "env": env_name, "agent": agent.kind,
                                   "eval seed": config.eval_seed, "greedy": config.eval_greedy,
                                   "held-out result": held.line})
    row = json_safe({"eval_seed": config.eval_seed, "greedy": config.eval_greedy,
                  **held.to_dict()})
    write_text_atomic(out_dir / "heldout.json", json.dumps(row, indent=2) + "\n")
    return row


def train(
    agent: Agent,
    env_name: str,
    config: PPOConfig,
    out_dir: Path,
    *,
    env_options: dict[str, Any] | None = None,
    on_update: Callable[[dict[str, Any]], None] | None = None,
    tensorboard: bool = False,
    accelerator: Any = None,
    html: Path | None = None,
) -> TrainResult:
    """Train ``agent`` on ``env_name`` with PPO from scratch, writing into ``out_dir``.

    Seed the global RNGs (:func:`seed_everything`) before building the agent for a
    reproducible initialization. ``on_update(metrics)`` runs on the main process after
    every update (the metrics.jsonl line plus ``total_steps``); raising
    KeyboardInterrupt there (or pressing Ctrl-C anywhere) stops training cleanly.

    Metrics per update: ``update``, ``global_step``, ``episodes`` (finished so far, all
    processes), ``mean_return``/``std_return``/``success_rate``/``mean_length`` over the
    episodes that finished during the update's rollout (``null`` when none did), the
    losses and diagnostics averaged over its minibatches, ``lr``/``value_lr`` used, and
    ``sps`` (steps per second since this call started), ``elapsed_s`` (seconds since this
    call started) and ``threads`` (torch threads at the end of the update): timing, see
    ``TIMING_KEYS``.
    ``html``: write the closing held-out evaluation's first episodes as an episode page.
    """
    out_dir = Path(out_dir)
    for parent in (out_dir, *list(out_dir.parents)[:3]):
        if (parent / "vlmagent.json").is_file():
            raise VlmAgentError(
                f"--out {out_dir} is inside the checkpoint folder {parent}; pick a run "
                "folder outside it"
            )
    acc = accelerator if accelerator is not None else make_accelerator()
    with _locked(out_dir, acc):
        taken = (out_dir / "config.json").exists()
        # Every process looks before the main one writes config.json.
        acc.wait_for_everyone()
        if taken:
            raise VlmAgentError(
                f"{out_dir} already holds a training run; resume it with --resume {out_dir} "
                "or pick another --out"
            )
        return train_loop(
            agent,
            env_name,
            config,
            out_dir,
            env_options=dict(env_options or {}),
            on_update=on_update,
            tensorboard=tensorboard,
            accelerator=acc,
            html=html,
        )


@contextlib.contextmanager
def _locked(run_dir: Path, acc: Any) -> Iterator[None]:
    """Hold the run folder's lock (main process) for the block; every process learns
    whether the main one got it."""
    lock = RunLock(run_dir)
    error = None
    if acc.is_main_process:
        try:
            lock.acquire()
        except VlmAgentError as exc:
            error = str(exc)
    if acc.num_processes > 1:
        from accelerate.utils import broadcast_object_list

        error = broadcast_object_list([error])[0]
    if error:
        raise VlmAgentError(error)
    try:
        if acc.is_main_process:
            clean_stale_temporaries(run_dir)
        yield
    finally:
        lock.release()


def resume(
    run_dir: Path,
    *,
    total_steps: int | None = None,
    on_update: Callable[[dict[str, Any]], None] | None = None,
    tensorboard: bool = False,
    accelerator: Any = None,
    html: Path | None = None,
) -> TrainResult:
    """Continue the run in ``run_dir`` from its latest checkpoint, exactly.

    ``total_steps`` extends (or shortens) the run; it changes the learning-rate schedule
    when ``anneal_lr`` is on.
    """
    run_dir = Path(run_dir)
    if (run_dir / "config.json").is_file() and not _any_checkpoint(run_dir):
        # Stopped before its first checkpoint: start again from step 0, same settings.
        ckpt, run_root = None, run_dir
    else:
        ckpt = latest_checkpoint(run_dir)
        # DIR may be the run directory or one of its checkpoints (step-N/ or final/).
        run_root = run_dir
        if not (run_dir / "config.json").is_file():
            run_root = (ckpt.path.parent.parent if ckpt.path.parent.name == "checkpoints"
                        else ckpt.path.parent)
    config_path = run_root / "config.json"
    if not config_path.is_file():
        raise VlmAgentError(f"{run_root} has no config.json; is it a training run directory?")
    try:
        run_config = json.loads(config_path.read_text())
        config = PPOConfig.from_dict(run_config["ppo"])
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise VlmAgentError(f"{config_path} is malformed: {exc}") from None
    if total_steps is not None:
        config = replace(config, total_steps=int(total_steps))
    env_options = dict(run_config.get("env_options") or {})
    if ckpt is None:
        seed_everything(config.seed)  # the initial weights of the run as first started
        agent = agent_from_description(run_config["agent"], run_config["env"], env_options,
                                       origin=config_path)
        resume_state = None
    else:
        agent = rebuild_agent(ckpt)
        resume_state = ckpt.trainer_state()
    acc = accelerator if accelerator is not None else make_accelerator()
    with _locked(run_root, acc):
        return train_loop(
            agent,
            run_config["env"],
            config,
            run_root,
            env_options=env_options,
            on_update=on_update,
            tensorboard=tensorboard,
            accelerator=acc,
            resume_state=resume_state,
            html=html,
        )


def _any_checkpoint(run_dir: Path) -> bool:
    from vlmagent.checkpoint import INFO_FILE

    return (run_dir / "final" / INFO_FILE).is_file() or any(
        (run_dir / "checkpoints").glob(f"step-*/{INFO_FILE}"))



def ppo_iteration(
    agent: Agent,
    runner: EnvRunner | EpisodeRunner,
    optimizer: torch.optim.Optimizer | None,
    params: list[torch.nn.Parameter],
    config: PPOConfig,
    perm_rng: np.random.Generator,
    world: int = 1,
) -> tuple[list[tuple[float, int]], dict[str, float], int]:
    """One PPO iteration: a rollout (or, for a group estimator, one complete episode per
    env), the advantages, the clipped-surrogate update.

    Returns the episodes that finished, as ``(return, length)``, the update's mean losses
    and diagnostics, and the env steps this process took.
    """
    if config.estimator.episodes:
        rollout = collect_episodes(agent, runner, state_keys=config.advantage == "gigpo")
    else:
        rollout = collect_rollout(agent, runner, config.num_steps)
    adv = rollout_advantages(rollout, config)
    losses = ppo_update(agent, optimizer, params, rollout, adv, config, perm_rng, world)
    return [(e.ret, e.length) for e in rollout.episodes], losses, rollout.steps_taken


def train_loop(
    agent: Agent,
    env_name: str,
    config: PPOConfig,
    out_dir: Path,
    *,
    env_options: dict[str, Any],
    on_update: Callable[[dict[str, Any]], None] | None = None,
    tensorboard: bool = False,
    accelerator: Any = None,
    resume_state: dict[str, Any] | None = None,
    html: Path | None = None,
) -> TrainResult:
    """The loop behind :func:`train` and :func:`resume`; the torch thread count follows
    the machine's load while it runs (:func:`vlmagent.threads.adaptive`)."""
    with threads.adaptive():
        return _train_loop(agent, env_name, config, out_dir, env_options=env_options,
                           on_update=on_update, tensorboard=tensorboard,
                           accelerator=accelerator, resume_state=resume_state, html=html)


def _train_loop(
    agent: Agent,
    env_name: str,
    config: PPOConfig,
    out_dir: Path,
    *,
    env_options: dict[str, Any],
    on_update: Callable[[dict[str, Any]], None] | None,
    tensorboard: bool,
    accelerator: Any,
    resume_state: dict[str, Any] | None,
    html: Path | None,
) -> TrainResult:
    if html is not None:
        from vlmagent.viewer import check_html_path

        check_html_path(html)
        if config.final_eval_episodes < 1:
            raise VlmAgentError("--html shows the closing held-out evaluation: it needs "
                                "--final-eval-episodes of at least 1")
    acc = accelerator if accelerator is not None else make_accelerator()
    rank, world, is_main = acc.process_index, acc.num_processes, acc.is_main_process
    episodes_mode = config.estimator.episodes
    steps_per_update = config.batch_size * world
    # A batch of episodes has as many steps as the episodes take: run by steps.
    num_updates = None if episodes_mode else config.total_steps // steps_per_update
    if num_updates is not None and num_updates < 1:
        raise VlmAgentError(
            f"total steps {config.total_steps} is less than one update "
            f"({config.num_envs} envs x {config.num_steps} steps x {world} processes)"
        )
    out_dir = Path(out_dir)
    progress = {"step": 0}  # what the LR schedule reads in episode mode
    optimizer, scheduler, params = _optimizer(agent, config, num_updates, acc.device, world,
                                              progress)
    runner, perm_rng, counters = _start_state(env_name, env_options, config, rank, world,
                                              optimizer, scheduler, resume_state, agent.device)
    progress["step"] = counters["global_step"]
    if num_updates is not None:
        counters["update"] = min(counters["update"], num_updates)

    def finished() -> bool:
        if num_updates is None:
            return counters["global_step"] >= config.total_steps
        return counters["update"] >= num_updates

    planned = config.total_steps if num_updates is None else num_updates * steps_per_update
    run_config = {
        "env": env_name,
        "env_options": env_options,
        "agent": agent.describe(),
        "ppo": config.to_dict(),
        "seed": config.seed,
        "world_size": world,
        "package_version": __version__,
    }
    log = RunWriter(out_dir, run_config, start_step=counters["global_step"],
                    tensorboard=tensorboard, tb_tags=TB_TAGS, enabled=is_main)
    ckpts = Checkpoints(out_dir, agent, {"env": env_name, "env_options": env_options,
                                         "world_size": world}, world)

    def save(path: Path, gather: bool = True) -> Path:
        # Every process calls this (the rank states are gathered); the main one writes.
        ranks = _gather([_rank_state(runner, perm_rng)], world) if gather else [
            _rank_state(runner, perm_rng)]
        if is_main:
            ckpts.save(path, dict(counters), optimizer, scheduler, ranks)
        if gather:
            acc.wait_for_everyone()
        return path

    start_time, start_step = time.time(), counters["global_step"]
    last_metrics: dict[str, Any] | None = None
    saved_step = counters["global_step"] if resume_state is not None else None
    try:
        with StopSignals(quiet=not is_main) as stop:
            while not finished():
                lr_now = _group_lr(optimizer, "policy", config.lr)
                value_lr_now = _group_lr(optimizer, "value", config.value_lr)
                try:
                    episodes, losses, taken = ppo_iteration(agent, runner, optimizer, params,
                                                            config, perm_rng, world)
                except NonFiniteUpdate as exc:
                    last = (f"the last checkpoint is step {saved_step}" if saved_step
                            else "no checkpoint was written")
                    raise VlmAgentError(
                        f"update {counters['update'] + 1} produced a non-finite loss or "
                        f"gradient ({exc.grad_norm}); stopped without saving it ({last}); "
                        "try a smaller --lr or --max-grad-norm"
                    ) from None
                prev_step = counters["global_step"]
                counters["global_step"] += (
                    int(_all_reduce_sum(torch.tensor([float(taken)]), world)[0])
                    if episodes_mode else steps_per_update)
                counters["update"] += 1
                progress["step"] = counters["global_step"]
                if scheduler is not None:
                    with warnings.catch_warnings():
                        # An update without signal takes no optimizer step; the schedule
                        # still follows the steps taken.
                        warnings.filterwarnings("ignore", "Detected call of `lr_scheduler")
                        scheduler.step()
                episodes = _gather(episodes, world)
                counters["episodes"] += len(episodes)
                elapsed = max(time.time() - start_time, 1e-9)
                last_metrics = json_safe({
                    **counters,
                    **_episode_stats(episodes),
                    **losses,
                    "lr": lr_now,
                    "value_lr": value_lr_now if config.estimator.needs_critic else None,
                    "sps": int((counters["global_step"] - start_step) / elapsed),
                    "elapsed_s": round(elapsed, 1),
                    "threads": torch.get_num_threads(),
                })
                log.metrics(last_metrics)
                step = counters["global_step"]
                if _crossed(step, prev_step, config.eval_every):
                    if is_main:  # held-out seeds, isolated RNG: training is unaffected
                        log.evaluation(step, _evaluate(agent, env_name, config, env_options))
                    acc.wait_for_everyone()
                if _crossed(step, prev_step, config.checkpoint_every) and not finished():
                    saved_step = step
                    save(ckpts.step_path(step))
                if is_main and on_update is not None:
                    try:
                        on_update({**last_metrics, "total_steps": planned})
                    except KeyboardInterrupt:  # a callback's way to stop (at this boundary)
                        stop.request()
                if stop.agreed(world):
                    path = ckpts.step_path(step)
                    if saved_step != step:
                        save(path)
                    return TrainResult("interrupted", step, out_dir, path, last_metrics)
        save(ckpts.final_path)
        heldout = None
        if is_main and config.final_eval_episodes > 0:
            heldout = _final_vs_start(agent, env_name, config, env_options, out_dir, html)
        acc.wait_for_everyone()
        return TrainResult("completed", counters["global_step"], out_dir, ckpts.final_path,
                           last_metrics, heldout, html if is_main else None)
    except KeyboardInterrupt:
        # A second signal, mid-update: nothing consistent to save; the last checkpoint
        # (or none: the run restarts from step 0 on --resume) stays as it was.
        step = saved_step if saved_step is not None else 0
        path = ckpts.step_path(step) if saved_step is not None else out_dir
        return TrainResult("interrupted", step, out_dir, path, last_metrics)
    finally:
        log.close()
        runner.close()


def _optimizer(agent: Agent, config: PPOConfig, num_updates: int | None, device: Any,
               world: int, progress: dict[str, int]
               ) -> tuple[torch.optim.Optimizer | None, Any, list[torch.nn.Parameter]]:
    """Adam over the agent's parameter groups (two learning rates; no "value" group when
    the estimator uses no critic), the linear schedule (by updates, or, for batches of
    episodes, by ``progress["step"]`` of ``total_steps``), and the flat parameter list;
    parameters broadcast from rank 0."""
    if agent.device != device:
        agent.to(device)
    agent.train()
    lrs = {"policy": config.lr, "value": config.value_lr}
    groups = agent.trainable_groups()
    if not config.estimator.needs_critic:
        groups = {k: v for k, v in groups.items() if k != "value"}
    param_groups = [{"params": list(ps), "lr": lrs[name], "name": name}
                    for name, ps in groups.items() if ps]
    params = [p for g in param_groups for p in g["params"]]
    if not params:
        return None, None, params
    optimizer = torch.optim.Adam(param_groups, eps=config.adam_eps)

    def lr_lambda(k: int) -> float:  # CleanRL's frac = 1 - (update - 1) / num_updates
        if not config.anneal_lr:
            return 1.0
        if num_updates is None:
            return max(0.0, 1.0 - progress["step"] / config.total_steps)
        return max(0.0, 1.0 - k / num_updates)

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda)
    if world > 1:
        import torch.distributed as dist

        # Every trainable group, also one the estimator leaves out of the optimizer (the
        # value head without a critic): every rank holds the same agent.
        for ps in agent.trainable_groups().values():
            for p in ps:
                dist.broadcast(p.data, src=0)
    return optimizer, scheduler, params


def _start_state(env_name: str, env_options: dict[str, Any], config: PPOConfig, rank: int,
                 world: int, optimizer: Any, scheduler: Any,
                 resume_state: dict[str, Any] | None, acc_device: Any = "cpu"
                 ) -> tuple[EnvRunner, np.random.Generator, dict[str, int]]:
    """This process's envs, RNGs and counters: fresh (seeded) or from a checkpoint."""
    from vlmagent.envs import make_env, make_vec_env

    seeds = [config.seed + rank * config.num_envs + i for i in range(config.num_envs)]

    def new_runner(start_seeds: list[int]) -> EnvRunner | EpisodeRunner:
        if config.estimator.episodes:
            envs = [make_env(env_name, **env_options) for _ in range(config.num_envs)]
            return EpisodeRunner(envs, config.group_size, config.seed, rank)
        return EnvRunner(make_vec_env(env_name, config.num_envs, seed=start_seeds[0],
                                      **env_options), start_seeds)

    perm_rng = np.random.default_rng(config.seed + rank)
    counters = {"update": 0, "global_step": 0, "episodes": 0}
    if resume_state is None:
        seed_everything(config.seed + rank)
        return new_runner(seeds), perm_rng, counters
    if resume_state.get("version") != STATE_VERSION:
        raise VlmAgentError(
            f"trainer state version {resume_state.get('version')!r} is not {STATE_VERSION}"
        )
    counters = {"update": int(resume_state["update"]),
                "global_step": int(resume_state["global_step"]),
                "episodes": int(resume_state["episodes"])}
    if optimizer is not None and resume_state.get("optimizer") is not None:
        optimizer.load_state_dict(resume_state["optimizer"])
        scheduler.load_state_dict(resume_state["scheduler"])
    rank_states = resume_state["ranks"]
    if rank < len(rank_states):
        runner = new_runner(seeds)
        _load_rank_state(rank_states[rank], runner, perm_rng)
    else:
        # This rank was not in the checkpoint (more processes now): fresh envs.
        seed_everything(config.seed + rank + counters["global_step"])
        runner = new_runner([s + counters["global_step"] for s in seeds])
    saved_threads, threads = resume_state.get("torch_threads"), torch.get_num_threads()
    saved_device = resume_state.get("device")
    if rank == 0 and ((saved_threads not in (None, threads))
                      or (saved_device not in (None, str(acc_device)))):
        print(f"note: checkpointed with {saved_threads} torch threads on {saved_device}, "
              f"resuming with {threads} on {acc_device}: the run continues to numerical "
              "precision (about 1e-8 in the losses), not bit for bit", file=sys.stderr)
    if int(resume_state.get("world_size", world)) != world and not config.estimator.episodes:
        # Another number of processes: count updates by steps (not exact any more).
        counters["update"] = counters["global_step"] // (config.batch_size * world)
    return runner, perm_rng, counters


def _evaluate(agent: Agent, env_name: str, config: PPOConfig, env_options: dict[str, Any]
              ) -> dict[str, Any]:
    from vlmagent.evaluate import evaluate

    stats = evaluate(agent, env_name, episodes=config.eval_episodes, seed=config.eval_seed,
                     greedy=config.eval_greedy, env_options=env_options)
    agent.train()
    return stats.to_dict()
