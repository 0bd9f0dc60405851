"""The PPO training loop, for every agent behind the :class:`~vlmagent.agents.base.Agent`
interface (it never looks at the agent's type).

:func:`ppo_iteration` is one PPO iteration as in CleanRL's ``ppo.py`` (a batch from the
run's :class:`~vlmagent.ppo.sources.BatchSource`, its advantages, epochs x minibatches of
the clipped loss in :func:`~vlmagent.ppo.update.ppo_update`); :func:`train_loop` runs it
with metrics, evaluation and checkpoints around it, on the process's
:class:`~vlmagent.ppo.run.Run`. The closing reports (the held-out comparison,
the episode page) are the commands' (:mod:`vlmagent.runs`): the trainer trains.

Deviations from vanilla PPO (and from CleanRL):

1. **Truncation** (a time limit) ends the return like termination by default
   (CleanRL), because here the time limit is part of the task; with
   ``bootstrap_truncation`` it is bootstrapped from the value of the final observation
   (SB3); see :mod:`vlmagent.ppo.gae`.
2. **Autoreset steps are dropped.** Gymnasium 1.x vector envs reset on the step after a
   done; that step (action ignored, reward 0) is not a transition and is excluded from
   every loss, from advantage normalization and from explained variance. Minibatches
   are drawn from the real transitions only, so their sizes can differ by a few samples.
3. **Separate learning rates**: the agent's "policy" group (LoRA adapters, CNN
   trunk+actor), its "head" group (the VLM's ``--policy-head``, ``head_lr``) and its
   "value" group (value head, critic) are separate Adam parameter groups, all annealed
   linearly when ``anneal_lr``.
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
   envs' state (the batch source's: :class:`~vlmagent.ppo.rollout.EnvRunner`'s replay
   state, or the number of episode batches played), so on the CPU a resumed run writes
   the same ``metrics.jsonl`` lines (``sps`` aside) as one that was never stopped.
   Stopping: Ctrl-C or SIGTERM (or ``on_update`` raising KeyboardInterrupt) sets a flag
   that the loop reads between updates; the run saves the update it just finished as
   ``checkpoints/step-N/`` and returns ``"interrupted"`` (the CLI exits 130). A second
   signal stops at once, keeping the last checkpoint. The files and checkpoints are
   written by :mod:`vlmagent.ppo.runio`, which also holds the run folder's lock (one
   writer at a time).

8. **A KL trust region** on the full action distribution: ``kl_coef`` adds
   ``kl_coef * KL(rollout policy || current policy)`` to the loss, and ``max_kl`` stops
   the update (its remaining minibatches and epochs, the current step not taken) as
   soon as a minibatch's policy has moved further than that from the rollout's (SB3 stops
   on its sampled estimate; one destructive step of a small LoRA model can undo a run).
9. **Batches of complete episodes** for the critic-free group estimators (``grpo``,
   ``rloo``, ``gigpo``; :mod:`vlmagent.ppo.advantages`): one episode per env, the envs
   of a group from one seed, instead of fixed-length rollout fragments; such a run
   counts its budget and anneals its learning rate by the steps taken, not by updates
   (:class:`~vlmagent.ppo.sources.EpisodeSource`).

The agent stays in ``train()`` mode for rollouts too (the bitsandbytes 4-bit trap in
PLATFORM.md); rollouts run under ``torch.no_grad`` via ``agent.act``.
"""
from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from vlmagent import threads
from vlmagent.agents import build_agent
from vlmagent.agents.base import Agent
from vlmagent.checkpoint import rebuild_agent
from vlmagent.errors import RunInUse, VlmAgentError
from vlmagent.evaluate import success_rate
from vlmagent.fileio import json_safe
from vlmagent.ppo.advantages import Advantages
from vlmagent.ppo.config import PPOConfig
from vlmagent.ppo.distributed import all_reduce_sum, broadcast_object, make_accelerator
from vlmagent.ppo.rollout import Episode
from vlmagent.ppo.run import Run, open_run
from vlmagent.ppo.runio import RunLock, StopSignals
from vlmagent.ppo.sources import BatchSource
from vlmagent.ppo.update import NonFiniteUpdate, exact_kl, ppo_update
from vlmagent.rundir import RunDir, enclosing_checkpoint, latest_checkpoint

__all__ = ["TIMING_KEYS", "Iteration", "TrainResult", "exact_kl", "ppo_iteration", "ppo_update",
           "read_run_config", "resume", "rollout_advantages", "train", "train_loop"]

#: metrics.jsonl keys that depend on wall-clock time or on the machine's load (differ
#: between identical runs): steps/s, and the torch thread count (:mod:`vlmagent.threads`).
TIMING_KEYS = ("sps", "elapsed_s", "threads")


@dataclass(frozen=True)
class TrainResult:
    """How a training call ended, and what it trained."""

    status: str
    """``"completed"`` or ``"interrupted"``."""
    global_step: int
    out_dir: Path
    checkpoint: Path
    """The final checkpoint when completed, the step checkpoint written on interrupt."""
    last_metrics: dict[str, Any] | None = None
    heldout: dict[str, Any] | None = None
    """The final policy against the starting policy on held-out episodes
    (:meth:`vlmagent.heldout.HeldOut.to_dict`), when a closing report evaluated it
    (:func:`vlmagent.runs.closing_reports`)."""
    html: Path | None = None
    """The episode page of the final policy's held-out episodes, when asked for."""
    agent: Agent | None = field(default=None, repr=False, compare=False)
    """The trained agent (in ``train()`` mode)."""
    env_name: str = ""
    env_options: dict[str, Any] = field(default_factory=dict)
    config: PPOConfig | None = None
    is_main: bool = True
    """Written by the main process (of several: ``accelerate launch``)."""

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


# --------------------------------------------------------------------------- iteration


def rollout_advantages(rollout: Any, config: PPOConfig) -> Advantages:
    """The advantages of a rollout or episode batch by ``config.advantage``
    (:data:`vlmagent.ppo.advantages.ESTIMATORS`; GAE: a timeout ends the return unless
    ``config.bootstrap_truncation``, deviation 1)."""
    return config.estimator.compute(rollout, config)


class Iteration(NamedTuple):
    """What one PPO iteration gives the loop."""

    episodes: list[Episode]
    """The episodes that finished during its batch."""
    losses: dict[str, float]
    """The update's mean losses and diagnostics."""
    steps_taken: int
    """The env steps this process took."""


def ppo_iteration(
    agent: Agent,
    source: BatchSource,
    optimizer: torch.optim.Optimizer | None,
    params: list[torch.nn.Parameter],
    config: PPOConfig,
    perm_rng: np.random.Generator,
    world: int = 1,
) -> Iteration:
    """One PPO iteration: a batch from ``source`` (a rollout, or for a group estimator one
    complete episode per env), the advantages, the clipped-surrogate update."""
    rollout = source.collect(agent)
    adv = rollout_advantages(rollout, config)
    losses = ppo_update(agent, optimizer, params, rollout, adv, config, perm_rng, world)
    if rollout.invalid_share is not None:  # a generating policy; the mean over processes
        share = all_reduce_sum(torch.tensor([rollout.invalid_share]), world)
        losses["invalid_share"] = float(share[0]) / world
    return Iteration(rollout.episodes, losses, rollout.steps_taken)


# --------------------------------------------------------------------------- loop


def train_loop(run: Run, on_update: Callable[[dict[str, Any]], None] | None = None
               ) -> TrainResult:
    """PPO iterations until the run's budget is spent, with metrics, periodic evaluation
    and checkpoints, stopping cleanly on a signal (deviation 7)."""
    config, counters = run.config, run.counters
    clock = (time.time(), counters["global_step"])
    last: dict[str, Any] | None = None
    try:
        with StopSignals(quiet=not run.is_main) as stop:
            while not run.finished():
                prev_step = counters["global_step"]
                last = _update(run, clock)
                step = counters["global_step"]
                if _crossed(step, prev_step, config.eval_every):
                    _evaluate(run, step)
                if _crossed(step, prev_step, config.checkpoint_every) and not run.finished():
                    run.save(run.dir.step(step))
                if run.is_main and on_update is not None:
                    try:
                        on_update({**last, "total_steps": run.planned_steps})
                    except KeyboardInterrupt:  # a callback's way to stop (at this boundary)
                        stop.request()
                if stop.agreed(run.world):
                    if run.saved_step != step:
                        run.save(run.dir.step(step))
                    return _result(run, "interrupted", run.dir.step(step), last)
        run.save(run.dir.final)
        return _result(run, "completed", run.dir.final, last)
    except KeyboardInterrupt:
        # A second signal, mid-update: nothing consistent to save; the last checkpoint
        # (or none: the run restarts from step 0 on --resume) stays as it was.
        saved = run.saved_step
        path = run.dir.step(saved) if saved is not None else run.dir.root
        return _result(run, "interrupted", path, last, step=saved or 0)


def _update(run: Run, clock: tuple[float, int]) -> dict[str, Any]:
    """One PPO iteration, counted and logged; returns its metrics line."""
    lr_now, value_lr_now = run.learning_rates()
    try:
        done = ppo_iteration(run.agent, run.source, run.optimizer, run.params, run.config,
                             run.perm_rng, run.world)
    except NonFiniteUpdate as exc:
        last = (f"the last checkpoint is step {run.saved_step}" if run.saved_step
                else "no checkpoint was written")
        raise VlmAgentError(
            f"update {run.counters['update'] + 1} produced a non-finite loss or gradient "
            f"({exc.grad_norm}); stopped without saving it ({last}); try a smaller --lr or "
            "--max-grad-norm"
        ) from None
    episodes = run.advance(done.steps_taken, done.episodes)
    probe = run.probe.measure(run.agent) if run.probe is not None else {}
    elapsed = max(time.time() - clock[0], 1e-9)
    metrics = json_safe({
        **run.counters,
        **_episode_stats(episodes),
        **done.losses,
        **probe,
        "lr": lr_now,
        "value_lr": value_lr_now if run.config.estimator.needs_critic else None,
        "sps": int((run.counters["global_step"] - clock[1]) / elapsed),
        "elapsed_s": round(elapsed, 1),
        "threads": torch.get_num_threads(),
    })
    run.writer.metrics(metrics)
    return metrics


def _result(run: Run, status: str, checkpoint: Path, last: dict[str, Any] | None,
            step: int | None = None) -> TrainResult:
    return TrainResult(status, run.counters["global_step"] if step is None else step,
                       run.dir.root, checkpoint, last, agent=run.agent, env_name=run.env_name,
                       env_options=dict(run.env_options), config=run.config,
                       is_main=run.is_main)


def _episode_stats(episodes: list[Episode]) -> dict[str, float]:
    if not episodes:
        nan = float("nan")
        return {"mean_return": nan, "std_return": nan, "success_rate": nan, "mean_length": nan}
    rets = np.array([e.ret for e in episodes], dtype=np.float64)
    lens = np.array([e.length for e in episodes], dtype=np.float64)
    return {
        "mean_return": float(rets.mean()),
        "std_return": float(rets.std()),
        "success_rate": success_rate(rets),
        "mean_length": float(lens.mean()),
    }


def _crossed(step: int, prev: int, every: int) -> bool:
    return every > 0 and step // every > prev // every


def _evaluate(run: Run, step: int) -> None:
    """A periodic evaluation on held-out seeds (the main process; its own RNG, so training
    is unaffected), logged to eval.jsonl."""
    if run.is_main:
        from vlmagent.evaluate import evaluate

        config = run.config
        stats = evaluate(run.agent, run.env_name, episodes=config.eval_episodes,
                         seed=config.eval_seed, greedy=config.eval_greedy,
                         env_options=run.env_options)
        run.agent.train()
        run.writer.evaluation(step, stats.to_dict())
    run.acc.wait_for_everyone()


# --------------------------------------------------------------------------- entry points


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
    on_finish: Callable[[TrainResult], TrainResult] | None = None,
) -> TrainResult:
    """Train ``agent`` on ``env_name`` with PPO from scratch, writing into ``out_dir``.

    Seed the global RNGs (:func:`vlmagent.seeding.seed_everything`) before building the
    agent for a reproducible initialization. ``on_update(metrics)`` runs on the main
    process after every update (the metrics.jsonl line plus ``total_steps``); raising
    KeyboardInterrupt there (or pressing Ctrl-C anywhere) stops training cleanly.

    Metrics per update: ``update``, ``global_step``, ``episodes`` (finished so far, all
    processes), ``mean_return``/``std_return``/``success_rate``/``mean_length`` over the
    episodes that finished during the update's rollout (``null`` when none did), the
    losses and diagnostics averaged over its minibatches, ``lr``/``value_lr`` used, and
    ``sps`` (steps per second since this call started), ``elapsed_s`` (seconds since this
    call started) and ``threads`` (torch threads at the end of the update): timing, see
    ``TIMING_KEYS``.

    ``on_finish(result)``: run by every process after a completed run, still holding the
    run folder's lock (the closing reports of :mod:`vlmagent.runs`); returns the result.
    """
    run_dir = RunDir(out_dir)
    inside = enclosing_checkpoint(run_dir.root)
    if inside is not None:
        raise VlmAgentError(f"--out {run_dir} is inside the checkpoint folder {inside}; pick a "
                            "run folder outside it")
    return _train(agent, env_name, config, run_dir, env_options=dict(env_options or {}),
                  fresh=True, resume_state=None, on_update=on_update, tensorboard=tensorboard,
                  accelerator=accelerator, on_finish=on_finish)


def resume(
    run_dir: Path,
    *,
    total_steps: int | None = None,
    on_update: Callable[[dict[str, Any]], None] | None = None,
    tensorboard: bool = False,
    accelerator: Any = None,
    on_finish: Callable[[TrainResult], TrainResult] | None = None,
) -> TrainResult:
    """Continue the run in ``run_dir`` (the run folder or one of its checkpoints) from its
    latest checkpoint, exactly; a run stopped before its first checkpoint starts again
    from step 0 with the same settings.

    ``total_steps`` extends (or shortens) the run; it changes the learning-rate schedule
    when ``anneal_lr`` is on. ``on_update``, ``on_finish``: as for :func:`train`.
    """
    path = Path(run_dir)
    run = RunDir.of(path)
    ckpt = None if run.is_run and not run.has_checkpoint else latest_checkpoint(path)
    run_config, config = read_run_config(run)
    if total_steps is not None:
        config = replace(config, total_steps=int(total_steps))
    env_options = dict(run_config.get("env_options") or {})
    if ckpt is None:
        # Seeded as a fresh run is: the initial weights of the run as first started.
        agent = build_agent(run_config["agent"], run_config["env"], env_options,
                            seed=config.seed, origin=run.config)
        state = None
    else:
        agent, state = rebuild_agent(ckpt), ckpt.trainer_state()
    return _train(agent, run_config["env"], config, run, env_options=env_options,
                  fresh=False, resume_state=state, on_update=on_update, tensorboard=tensorboard,
                  accelerator=accelerator, on_finish=on_finish)


def read_run_config(run: RunDir) -> tuple[dict[str, Any], PPOConfig]:
    """A run's ``config.json`` and the PPO settings in it."""
    if not run.is_run:
        raise VlmAgentError(f"{run} has no {run.config.name}; is it a training run directory?")
    try:
        run_config = json.loads(run.config.read_text())
        return run_config, PPOConfig.from_dict(run_config["ppo"])
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise VlmAgentError(f"{run.config} is malformed: {exc}") from None


def _train(agent: Agent, env_name: str, config: PPOConfig, run_dir: RunDir, *,
           env_options: dict[str, Any], fresh: bool, resume_state: dict[str, Any] | None,
           on_update: Callable[[dict[str, Any]], None] | None, tensorboard: bool,
           accelerator: Any, on_finish: Callable[[TrainResult], TrainResult] | None
           ) -> TrainResult:
    """Open the run under its lock and train it; the torch thread count follows the
    machine's load meanwhile (:func:`vlmagent.threads.adaptive`). ``fresh``: a new run,
    whose folder must not hold one."""
    if agent.generates and (config.kl_coef or config.max_kl is not None):
        raise VlmAgentError("--kl-coef and --max-kl need every action's probability, which "
                            "a generating policy (--policy generate) does not have")
    acc = make_accelerator(accelerator)
    with _locked(run_dir, acc, fresh), threads.adaptive():
        run = open_run(agent, env_name, config, run_dir, env_options=env_options,
                       accelerator=acc, resume_state=resume_state, tensorboard=tensorboard)
        try:
            result = train_loop(run, on_update)
        finally:
            run.close()
        if on_finish is not None and not result.interrupted:
            result = on_finish(result)
            acc.wait_for_everyone()
        return result


@contextlib.contextmanager
def _locked(run_dir: RunDir, acc: Any, fresh: bool) -> Iterator[None]:
    """Hold the run folder's lock (main process) for the block; every process learns
    whether the main one got it. ``fresh``: the folder must hold no run yet."""
    lock = RunLock(run_dir)
    error = None
    if acc.is_main_process:
        try:
            lock.acquire()
        except VlmAgentError as exc:
            error = (isinstance(exc, RunInUse), str(exc))
    error = broadcast_object(error, acc.num_processes)
    if error:
        in_use, message = error
        raise (RunInUse if in_use else VlmAgentError)(message)
    try:
        if fresh:
            taken = run_dir.config.exists()
            acc.wait_for_everyone()  # every process looks before the main one writes
            if taken:
                raise VlmAgentError(f"{run_dir} already holds a training run; resume it with "
                                    f"--resume {run_dir} or pick another --out")
        if acc.is_main_process:
            run_dir.clean_temporaries()
        yield
    finally:
        lock.release()
