"""One process's training run, built in one place (:func:`open_run`): the accelerator
(rank, world), the agent and its optimizer, the source of its batches (the envs,
:mod:`vlmagent.ppo.sources`), the counters, the run folder's writer and checkpoints. The
loop (:func:`vlmagent.ppo.trainer.train_loop`) reads it."""

from __future__ import annotations

import copy
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlmagent import __version__
from vlmagent.agents.base import Agent
from vlmagent.errors import VlmAgentError
from vlmagent.ppo.config import PPOConfig
from vlmagent.ppo.distributed import broadcast_parameters, gather
from vlmagent.ppo.probe import PolicyProbe
from vlmagent.ppo.rollout import Episode
from vlmagent.ppo.runio import STATE_VERSION, Checkpoints, RunWriter
from vlmagent.ppo.sources import BatchSource, source_type
from vlmagent.rundir import RunDir
from vlmagent.seeding import global_rng_state, seed_everything, set_global_rng_state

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
    "invalid_share": "charts/invalid_share",
    "probe_kl": "charts/probe_kl",
    "probe_entropy": "charts/probe_entropy",
}


@dataclass
class Run:
    """Everything one process of a training run holds while the loop runs."""

    agent: Agent
    env_name: str
    env_options: dict[str, Any]
    config: PPOConfig
    dir: RunDir
    acc: Any
    optimizer: torch.optim.Optimizer | None
    scheduler: Any
    params: list[torch.nn.Parameter]
    source: BatchSource
    """Where the batches come from (rollout fragments or complete episodes): the envs,
    and the run's budget in updates or in steps."""
    perm_rng: np.random.Generator
    counters: dict[str, int]
    """``update``, ``global_step``, ``episodes``: what the metrics lines and the LR
    schedule (batches of episodes) count by."""
    writer: RunWriter
    checkpoints: Checkpoints
    saved_step: int | None
    """The global step of the newest checkpoint this run can go back to."""
    probe: PolicyProbe | None = None
    """The main process's probe of how far the policy moved (``probe_states``)."""

    @property
    def rank(self) -> int:
        return int(self.acc.process_index)

    @property
    def world(self) -> int:
        return int(self.acc.num_processes)

    @property
    def is_main(self) -> bool:
        return bool(self.acc.is_main_process)

    @property
    def planned_steps(self) -> int:
        return self.source.planned_steps

    def finished(self) -> bool:
        return self.source.finished(self.counters)

    def learning_rates(self) -> tuple[float, float]:
        """The current (policy, value) learning rates (the configured ones without a group)."""
        return (_group_lr(self.optimizer, "policy", self.config.lr),
                _group_lr(self.optimizer, "value", self.config.value_lr))

    def advance(self, steps_taken: int, episodes: list[Episode]) -> list[Episode]:
        """Count one update (``steps_taken`` env steps by this process), step the LR
        schedule; returns every process's finished ``episodes``."""
        self.source.advance(self.counters, steps_taken)
        if self.scheduler is not None:
            with warnings.catch_warnings():
                # An update without signal takes no optimizer step; the schedule still
                # follows the steps taken.
                warnings.filterwarnings("ignore", "Detected call of `lr_scheduler")
                self.scheduler.step()
        episodes = gather(episodes, self.world)
        self.counters["episodes"] += len(episodes)
        return episodes

    def save(self, path: Path) -> Path:
        """Checkpoint the run at ``path`` (every process calls this: the processes'
        states are gathered; the main one writes)."""
        ranks = gather([self._rank_state()], self.world)
        if self.is_main:
            self.checkpoints.save(path, dict(self.counters), self.optimizer, self.scheduler,
                                  ranks)
        self.acc.wait_for_everyone()
        self.saved_step = self.counters["global_step"]
        return path

    def _rank_state(self) -> dict[str, Any]:
        """Everything one process owns: RNGs and its envs."""
        return {**global_rng_state(),
                "perm_rng": copy.deepcopy(self.perm_rng.bit_generator.state),
                "envs": self.source.state_dict()}

    def close(self) -> None:
        self.writer.close()
        self.source.close()


def _group_lr(optimizer: torch.optim.Optimizer | None, name: str, default: float) -> float:
    if optimizer is None:
        return default
    return next((g["lr"] for g in optimizer.param_groups if g["name"] == name), default)


def open_run(agent: Agent, env_name: str, config: PPOConfig, run_dir: RunDir, *,
             env_options: dict[str, Any], accelerator: Any,
             resume_state: dict[str, Any] | None, tensorboard: bool) -> Run:
    """This process's run: fresh (seeded) or from a checkpoint's trainer state."""
    acc = accelerator
    rank, world = acc.process_index, acc.num_processes
    source = source_type(config)(config, world)  # no envs yet; the budget is checked
    counters = {"update": 0, "global_step": 0, "episodes": 0}
    optimizer, scheduler, params = _optimizer(agent, config, source, acc.device, world,
                                              counters)
    perm_rng, start = _start_state(source, env_name, env_options, config, rank, optimizer,
                                   scheduler, resume_state, agent.device)
    counters.update(start)  # the same dict: the schedule reads it
    run_config = {"env": env_name, "env_options": env_options, "agent": agent.describe(),
                  "ppo": config.to_dict(), "seed": config.seed, "world_size": world,
                  "package_version": __version__}
    writer = RunWriter(run_dir, run_config, start_step=counters["global_step"],
                       tensorboard=tensorboard, tb_tags=TB_TAGS, enabled=acc.is_main_process)
    checkpoints = Checkpoints(agent, {"env": env_name, "env_options": env_options,
                                      "world_size": world}, world)
    probe = None
    if acc.is_main_process:
        probe = PolicyProbe.open(agent, env_name, env_options, config.probe_states, run_dir,
                                 fresh=counters["global_step"] == 0)
    return Run(agent, env_name, env_options, config, run_dir, acc, optimizer, scheduler, params,
               source, perm_rng, counters, writer, checkpoints,
               counters["global_step"] if resume_state is not None else None, probe)


def _optimizer(agent: Agent, config: PPOConfig, source: BatchSource, device: Any,
               world: int, counters: dict[str, int]
               ) -> tuple[torch.optim.Optimizer | None, Any, list[torch.nn.Parameter]]:
    """Adam over the agent's parameter groups (two learning rates; no "value" group when
    the estimator uses no critic), the linear schedule (the source's fraction: by updates,
    or, for batches of episodes, by ``counters["global_step"]`` of ``total_steps``), and
    the flat parameter list; parameters broadcast from rank 0."""
    if agent.device != device:
        agent.to(device)
    agent.train()
    lrs = {"policy": config.lr, "head": config.head_lr, "value": config.value_lr}
    groups = agent.trainable_groups()
    if not config.estimator.needs_critic:
        groups = {k: v for k, v in groups.items() if k != "value"}
    param_groups = [{"params": list(ps), "lr": lrs[name], "name": name}
                    for name, ps in groups.items() if ps]
    params = [p for g in param_groups for p in g["params"]]
    if not params:
        return None, None, params
    optimizer = torch.optim.Adam(param_groups, eps=config.adam_eps)

    def lr_lambda(k: int) -> float:
        if not config.anneal_lr:
            return 1.0
        return source.lr_fraction(k, counters["global_step"])

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda)
    # Every trainable group, also one the estimator leaves out of the optimizer (the value
    # head without a critic): every process holds the same agent.
    broadcast_parameters([p for ps in agent.trainable_groups().values() for p in ps], world)
    return optimizer, scheduler, params


def _start_state(source: BatchSource, env_name: str, env_options: dict[str, Any],
                 config: PPOConfig, rank: int, optimizer: Any, scheduler: Any,
                 resume_state: dict[str, Any] | None, acc_device: Any = "cpu"
                 ) -> tuple[np.random.Generator, dict[str, int]]:
    """This process's envs (opened in ``source``), RNGs and counters: fresh (seeded) or
    from a checkpoint."""
    seeds = [config.seed + rank * config.num_envs + i for i in range(config.num_envs)]
    perm_rng = np.random.default_rng(config.seed + rank)
    counters = {"update": 0, "global_step": 0, "episodes": 0}
    if resume_state is None:
        seed_everything(config.seed + rank)
        source.open(env_name, env_options, rank, seeds)
        return perm_rng, counters
    if resume_state.get("version") != STATE_VERSION:
        raise VlmAgentError(
            f"trainer state version {resume_state.get('version')!r} is not {STATE_VERSION}")
    counters = {k: int(resume_state[k]) for k in counters}
    if optimizer is not None and resume_state.get("optimizer") is not None:
        optimizer.load_state_dict(resume_state["optimizer"])
        scheduler.load_state_dict(resume_state["scheduler"])
    rank_states = resume_state["ranks"]
    if rank < len(rank_states):
        source.open(env_name, env_options, rank, seeds)
        source.load_state_dict(rank_states[rank]["envs"])
        set_global_rng_state(rank_states[rank])
        perm_rng.bit_generator.state = rank_states[rank]["perm_rng"]
    else:
        # This rank was not in the checkpoint (more processes now): fresh envs.
        seed_everything(config.seed + rank + counters["global_step"])
        source.open(env_name, env_options, rank, [s + counters["global_step"] for s in seeds])
    _note_inexact_resume(resume_state, rank, acc_device)
    saved_world = int(resume_state.get("world_size", source.world))
    return perm_rng, source.resumed(counters, saved_world)


def _note_inexact_resume(resume_state: dict[str, Any], rank: int, acc_device: Any) -> None:
    """Say so when the run goes on with another thread count or device: bit-exact resume
    holds at the same ones only."""
    saved_threads, threads = resume_state.get("torch_threads"), torch.get_num_threads()
    saved_device = resume_state.get("device")
    if rank == 0 and ((saved_threads not in (None, threads))
                      or (saved_device not in (None, str(acc_device)))):
        print(f"note: checkpointed with {saved_threads} torch threads on {saved_device}, "
              f"resuming with {threads} on {acc_device}: the run continues to numerical "
              "precision (about 1e-8 in the losses), not bit for bit", file=sys.stderr)
