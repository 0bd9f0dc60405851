"""The PPO update: ``update_epochs`` passes of minibatch PPO over one rollout.

:func:`ppo_update` reads on one screen; the loss of one minibatch is
:func:`minibatch_loss` (the clipped surrogate, entropy bonus, clipped value loss and the
exact-KL penalty, from :mod:`vlmagent.ppo.loss`). An update ends early by one of four
named rules:

- **no signal**: no sample with a non-zero advantage on any process: no step at all
  (``skipped`` = 1; an Adam step on an entropy-only gradient is as large as any other);
- **max_kl**: a minibatch's exact KL from the rollout's policy is over ``max_kl``: that
  step and the rest of the update are not taken (every process decides together);
- **target_kl**: an epoch's mean approx KL is over ``target_kl``: no more epochs;
- **non-finite**: a NaN/inf loss or gradient raises :class:`NonFiniteUpdate` before its
  step.

Collective safety: with several processes, every process reaches each collective
(``any_process``, ``sync_gradients``, ``all_reduce_sum``) the same number of times, also
with an empty minibatch (minibatch sizes differ a little; deviation 2 of
:mod:`vlmagent.ppo.trainer`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch

from vlmagent import threads
from vlmagent.agents.base import Agent
from vlmagent.ppo.advantages import Advantages
from vlmagent.ppo.config import PPOConfig
from vlmagent.ppo.distributed import all_reduce_sum, any_process, sync_gradients
from vlmagent.ppo.loss import (
    entropy_loss,
    explained_variance,
    normalize_advantages,
    policy_loss,
    value_loss,
)
from vlmagent.ppo.rollout import Rollout

LOSS_KEYS = ("policy_loss", "value_loss", "entropy", "approx_kl", "old_approx_kl", "clipfrac",
             "kl")


class NonFiniteUpdate(Exception):
    """A minibatch's loss or gradient was NaN/inf; its step was not taken."""

    def __init__(self, grad_norm: float) -> None:
        super().__init__(f"gradient norm {grad_norm}")
        self.grad_norm = grad_norm


def exact_kl(old_log_probs: torch.Tensor, new_log_probs: torch.Tensor) -> torch.Tensor:
    """Mean over states of KL(old || new) of the full action distributions, (B, A) each.

    Exact, not PPO's sampled estimate: every action's probability is known, so the
    update can see how far the whole policy moved, also on the actions not taken.
    """
    p_old = old_log_probs.exp()
    return (p_old * (old_log_probs - new_log_probs)).sum(-1).mean()


def _flat(x: torch.Tensor) -> torch.Tensor:
    return x.reshape(-1)  # (T, N) -> (T * N,)


@dataclass
class UpdateBatch:
    """One rollout flattened to samples, on the agent's device, as the update reads it."""

    rollout: Rollout
    inds: np.ndarray
    """The samples that take part: real transitions (not autoreset steps) that weigh > 0."""
    actions: torch.Tensor
    logprobs: torch.Tensor
    values: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    weights: torch.Tensor | None
    old_all: torch.Tensor | None
    """(samples, actions): every action's log-probability at rollout time."""
    norm_per_minibatch: bool
    signal: float
    """Taking-part samples with a non-zero advantage (before any normalization)."""

    @classmethod
    def build(cls, rollout: Rollout, adv: Advantages, config: PPOConfig, device: Any
              ) -> UpdateBatch:
        """The batch, its advantages normalized once over every taking-part sample when
        ``norm_adv_scope`` is ``batch`` (the others stay as they were, unused)."""
        valid = _flat(rollout.valid).numpy()
        weights = None if adv.weights is None else _flat(adv.weights).to(device)
        if weights is not None:
            valid = valid & (_flat(adv.weights) > 0).numpy()
        old_all = None
        if rollout.action_log_probs is not None:
            old_all = rollout.action_log_probs.reshape(-1, rollout.action_log_probs.shape[-1])
            old_all = old_all.to(device)
        inds = np.flatnonzero(valid)
        advantages = _flat(adv.advantages).to(device)
        picked = torch.as_tensor(inds, dtype=torch.long)
        signal = float((advantages[picked] != 0).sum())
        normalize = config.norm_adv and not config.estimator.normalized
        if normalize and config.norm_adv_scope == "batch":
            advantages = advantages.clone()
            advantages[picked] = normalize_advantages(advantages[picked])
        return cls(rollout, inds, _flat(rollout.actions).to(device),
                   _flat(rollout.logprobs).to(device), _flat(rollout.values).to(device),
                   advantages, _flat(adv.returns).to(device), weights, old_all,
                   normalize and config.norm_adv_scope == "minibatch", signal)


class MinibatchLoss(NamedTuple):
    loss: torch.Tensor
    terms: tuple[torch.Tensor, ...]
    """The values of :data:`LOSS_KEYS`, in that order."""

    @property
    def approx_kl(self) -> float:
        return float(self.terms[LOSS_KEYS.index("approx_kl")])


def minibatch_loss(agent: Agent, batch: UpdateBatch, mb: np.ndarray, config: PPOConfig
                   ) -> tuple[MinibatchLoss | None, torch.Tensor]:
    """The PPO loss of the samples ``mb`` (None when there are none) and their exact KL
    from the rollout's policy (0 when the rollout kept no per-action log-probabilities)."""
    kl = torch.zeros((), device=agent.device)
    if not len(mb):
        return None, kl
    newlogprob, entropy, newvalue, new_all = agent.evaluate_full(
        batch.rollout.flat_obs(mb), batch.actions[mb], batch.rollout.flat_samples(mb))
    if batch.old_all is not None:  # the same agent gave them: new_all too
        kl = exact_kl(batch.old_all[mb], new_all)
    advantages = batch.advantages[mb]
    if batch.norm_per_minibatch:
        advantages = normalize_advantages(advantages)
    weights = None if batch.weights is None else batch.weights[mb]
    pg = policy_loss(newlogprob, batch.logprobs[mb], advantages, config.clip_coef, weights)
    ent = entropy_loss(entropy, weights)
    loss = pg.pg_loss - config.ent_coef * ent
    v_loss = torch.full((), float("nan"))
    if config.estimator.needs_critic:
        v_loss = value_loss(newvalue, batch.values[mb], batch.returns[mb], config.clip_coef,
                            config.clip_vloss)
        loss = loss + config.vf_coef * v_loss
    if config.kl_coef:
        loss = loss + config.kl_coef * kl
    terms = (pg.pg_loss, v_loss, ent, pg.approx_kl, pg.old_approx_kl, pg.clipfrac, kl)
    return MinibatchLoss(loss, terms), kl


@dataclass
class _Sums:
    """What the update's metrics are averaged from."""

    sums: dict[str, float] = field(default_factory=lambda: dict.fromkeys(LOSS_KEYS, 0.0))
    samples: int = 0
    grad_norms: list[float] = field(default_factory=list)

    def add(self, out: MinibatchLoss, n: int) -> None:
        for key, value in zip(LOSS_KEYS, out.terms, strict=True):
            self.sums[key] += float(value.detach()) * n
        self.samples += n


def ppo_update(agent: Agent, optimizer: torch.optim.Optimizer | None,
               params: list[torch.nn.Parameter], rollout: Rollout, adv: Advantages,
               config: PPOConfig, perm_rng: np.random.Generator, world: int = 1
               ) -> dict[str, float]:
    """``update_epochs`` passes of minibatch PPO over one rollout; returns mean losses and
    diagnostics. Samples that weigh 0 (a group estimator's groups without signal) and
    autoreset steps leave the update; the stopping rules are in the module docstring."""
    batch = UpdateBatch.build(rollout, adv, config, agent.device)
    sums = _Sums()
    if not any_process(batch.signal > 0, world):  # rule "no signal"
        return _update_stats(sums, batch, adv, config, world, skipped=True)
    for _epoch in range(config.update_epochs):
        epoch_kl = torch.zeros(2)  # (sum of approx_kl * n, n)
        minibatches = np.array_split(perm_rng.permutation(batch.inds), config.num_minibatches)
        # Consecutive groups of grad_accum minibatches share one optimizer step.
        for i in range(0, len(minibatches), config.grad_accum):
            group = minibatches[i : i + config.grad_accum]
            if not _accumulate(agent, optimizer, batch, group, config, sums, epoch_kl, world):
                return _update_stats(sums, batch, adv, config, world)  # rule "max_kl"
            if optimizer is not None:
                _optimizer_step(optimizer, params, group, config, sums, world)
        if config.target_kl is not None:  # rule "target_kl"
            kl_sum, kl_n = all_reduce_sum(epoch_kl, world).tolist()
            if kl_n and kl_sum / kl_n > config.target_kl:
                break
    return _update_stats(sums, batch, adv, config, world)


def _accumulate(agent: Agent, optimizer: torch.optim.Optimizer | None, batch: UpdateBatch,
                group: list[np.ndarray], config: PPOConfig, sums: _Sums,
                epoch_kl: torch.Tensor, world: int) -> bool:
    """Backpropagate the mean loss of ``group``'s minibatches; False when rule "max_kl"
    stops the update (before this group's step)."""
    if optimizer is not None:
        optimizer.zero_grad(set_to_none=True)
    for mb in group:
        threads.adapt()
        out, kl = minibatch_loss(agent, batch, mb, config)
        # Every process decides together (none may skip a collective), also without samples.
        if config.max_kl is not None and any_process(float(kl.detach()) > config.max_kl, world):
            return False
        if out is None:
            continue
        if out.loss.requires_grad:
            (out.loss / len(group)).backward()
        sums.add(out, len(mb))
        epoch_kl += torch.tensor([out.approx_kl * len(mb), len(mb)])
    return True


def _optimizer_step(optimizer: torch.optim.Optimizer, params: list[torch.nn.Parameter],
                    group: list[np.ndarray], config: PPOConfig, sums: _Sums, world: int) -> None:
    """Average the gradients over processes, clip them, and step (rule "non-finite")."""
    # Every process reaches this once per group, even with no samples.
    sync_gradients(params, sum(len(mb) for mb in group), world)
    if config.clip_per_group:
        norms = [torch.nn.utils.clip_grad_norm_(g["params"], config.max_grad_norm)
                 for g in optimizer.param_groups]
        grad_norm = torch.linalg.vector_norm(torch.stack(norms))
    else:
        grad_norm = torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
    if not torch.isfinite(grad_norm):  # the same on every process (synced)
        raise NonFiniteUpdate(float(grad_norm))
    sums.grad_norms.append(float(grad_norm))
    optimizer.step()


def _update_stats(sums: _Sums, batch: UpdateBatch, adv: Advantages, config: PPOConfig,
                  world: int, skipped: bool = False) -> dict[str, Any]:
    """An update's metrics: loss means over every sample of every process, explained
    variance (with a critic), gradient norm, and the estimator's own metrics."""
    critic = config.estimator.needs_critic
    totals = all_reduce_sum(
        torch.tensor([*sums.sums.values(), float(sums.samples)], dtype=torch.float64), world)
    n_total = float(totals[-1])
    stats: dict[str, Any] = {
        k: (float(v) / n_total if n_total else float("nan"))
        for k, v in zip(LOSS_KEYS, totals[:-1], strict=True)
    }
    ev = float("nan")
    if critic:
        rollout = batch.rollout
        valid = rollout.valid.flatten()
        ev = explained_variance(_flat(rollout.values)[valid], _flat(adv.returns)[valid])
    ev_sum = all_reduce_sum(
        torch.tensor([0.0 if math.isnan(ev) else ev, 0.0 if math.isnan(ev) else 1.0]), world)
    stats["value_loss"] = stats["value_loss"] if critic else float("nan")
    stats["explained_variance"] = float(ev_sum[0] / ev_sum[1]) if ev_sum[1] else float("nan")
    stats["grad_norm"] = float(np.mean(sums.grad_norms)) if sums.grad_norms else float("nan")
    stats["skipped"] = int(skipped)
    if batch.old_all is None:  # no per-action distribution (a generating policy)
        stats["kl"] = float("nan")
    for key, value in adv.metrics.items():  # means over processes
        stats[key] = float(all_reduce_sum(torch.tensor([value]), world)[0]) / world
    return stats
