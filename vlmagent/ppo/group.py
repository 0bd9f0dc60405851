"""Critic-free advantages from groups of episodes that start in the same state: GRPO,
RLOO and GiGPO, over a batch of complete episodes laid out as a (T, N) rollout (env n's
episode in column n, ``valid`` False after its end).

The envs of a group reset from the same seed, so their episodes start from the same state
and differ only by the policy's sampling; comparing their returns gives a baseline with
no critic to fit (DeepSeekMath's GRPO; Ahmadian et al.'s RLOO; verl-agent's GiGPO).

- ``grpo``: every step of episode i gets ``(R_i - mean_g R) / (std_g R + eps)``, the
  group's mean and (population) std of the episode returns.
- ``rloo``: ``R_i - mean_{j != i} R_j`` (leave-one-out mean, no std scaling).
- ``gigpo`` (Feng et al. 2025): the episode part of ``grpo`` plus ``step_weight`` times a
  step part: the steps of a group taken from the same state (the same step key) form a
  step group, and a step gets its discounted return-to-go minus the step group's mean,
  over the step group's std (0 in a step group of one).

Departures from the papers, all for these gridworlds: returns are the env's episode
returns (a time-limit truncation counts as the end, there is no critic to bootstrap
from); std scaling uses the population std with ``eps = 1e-6`` and leaves a group of
equal returns at exactly 0 (such a group carries no signal, and the trainer drops it).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

EPS = 1e-6


def episode_returns(rewards: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Undiscounted return of each column's episode. rewards, valid: (T, N) -> (N,)"""
    return (rewards.double() * valid.double()).sum(0)


def episode_lengths(valid: torch.Tensor) -> torch.Tensor:
    """Steps of each column's episode. (T, N) -> (N,)"""
    return valid.long().sum(0)


def _group_stats(values: torch.Tensor, groups: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Per element: its group's size, sum and mean and population std. values, groups: (N,)"""
    ids, inverse = torch.unique(groups, return_inverse=True)
    size = torch.zeros(len(ids), dtype=torch.float64).index_add(0, inverse,
                                                                torch.ones_like(values))
    total = torch.zeros(len(ids), dtype=torch.float64).index_add(0, inverse, values)
    mean = total / size
    var = torch.zeros(len(ids), dtype=torch.float64).index_add(
        0, inverse, (values - mean[inverse]) ** 2) / size
    return size[inverse], total[inverse], mean[inverse], var.sqrt()[inverse]


def grpo_advantages(returns: torch.Tensor, groups: torch.Tensor, *, scale: bool = True
                    ) -> torch.Tensor:
    """``(R_i - mean_g) / (std_g + eps)`` (``scale``) or ``R_i - mean_g``. (N,) -> (N,)"""
    returns = returns.double()
    _, _, mean, std = _group_stats(returns, groups)
    adv = returns - mean
    if scale:
        adv = torch.where(std > 0, adv / (std + EPS), torch.zeros_like(adv))
    return adv


def rloo_advantages(returns: torch.Tensor, groups: torch.Tensor) -> torch.Tensor:
    """``R_i`` minus the mean of the OTHER returns of its group (0 in a group of one).
    (N,) -> (N,)"""
    returns = returns.double()
    size, total, _, _ = _group_stats(returns, groups)
    others = torch.where(size > 1, (total - returns) / (size - 1).clamp(min=1), returns)
    return returns - others


def returns_to_go(rewards: torch.Tensor, valid: torch.Tensor, gamma: float) -> torch.Tensor:
    """Discounted return from each step to its episode's end. (T, N) -> (T, N)"""
    out = torch.zeros(rewards.shape, dtype=torch.float64)
    running = torch.zeros(rewards.shape[1], dtype=torch.float64)
    r = rewards.double() * valid.double()
    for t in reversed(range(rewards.shape[0])):
        running = r[t] + gamma * running * valid[t].double()
        out[t] = running
    return out * valid.double()


@dataclass(frozen=True)
class StepGroups:
    """What the GiGPO step part saw (for the metrics)."""

    #: Share of valid steps whose step group has at least two steps.
    grouped_share: float
    #: Mean size of the step groups (over steps: the size of the group each step is in).
    mean_size: float


def step_group_advantages(
    rtg: torch.Tensor, keys: torch.Tensor, valid: torch.Tensor, groups: torch.Tensor, *,
    scale: bool = True,
) -> tuple[torch.Tensor, StepGroups]:
    """GiGPO's step part: among the steps of one episode group taken from the same state
    (equal ``keys``), return-to-go minus their mean (over their std with ``scale``).

    rtg: (T, N) discounted returns-to-go; keys: (T, N) int64 state keys; valid: (T, N);
    groups: (N,) episode group of each column. Returns (T, N) and the diagnostics.
    """
    t_len, n = rtg.shape
    mask = valid.bool().flatten()
    group_of = groups.view(1, n).expand(t_len, n).flatten()[mask]
    key = keys.flatten()[mask]
    values = rtg.double().flatten()[mask]
    # One id per (episode group, state): a step group.
    _, cell = torch.unique(torch.stack([group_of, key]), dim=1, return_inverse=True)
    size, _, mean, std = _group_stats(values, cell)
    adv = values - mean
    if scale:
        adv = torch.where(std > 0, adv / (std + EPS), torch.zeros_like(adv))
    out = torch.zeros(t_len * n, dtype=torch.float64)
    out[mask] = adv
    stats = StepGroups(float((size > 1).double().mean()) if size.numel() else 0.0,
                       float(size.mean()) if size.numel() else 0.0)
    return out.view(t_len, n), stats


def zero_groups(advantages: torch.Tensor, valid: torch.Tensor, groups: torch.Tensor
                ) -> torch.Tensor:
    """(N,) True for the columns of an episode group whose advantages are all 0 (on valid
    steps): such a group carries no learning signal."""
    nonzero = ((advantages != 0) & valid.bool()).any(0)  # (N,)
    ids, inverse = torch.unique(groups, return_inverse=True)
    signal = torch.zeros(len(ids), dtype=torch.float64).index_add(0, inverse, nonzero.double())
    return signal[inverse] == 0
