"""The advantage estimators PPO can use, one record each (``--advantage NAME``).

- ``gae``: the value head as the baseline (GAE, :mod:`vlmagent.ppo.gae`), on rollouts of
  ``num_steps`` per env; the value head trains.
- ``grpo``: the mean (and std) of the group's episode returns, on batches of complete
  episodes, ``group_size`` envs of a group from one seed; no critic.
- ``rloo``: the mean of the group's OTHER episode returns; the same batches.
- ``gigpo``: ``grpo`` + ``step_weight`` x the comparison with the group's other steps
  from the same state; the same batches.

Each ``compute(rollout, config)`` returns :class:`Advantages`: per-sample advantages, the
value targets (GAE only), per-sample loss weights, and metrics. For the group estimators
the weights carry two rules (issue 21's guards, measured to matter):

- a group whose advantages are all 0 (every episode got the same return, and no step
  group differs) carries no signal: its samples get weight 0 and leave the update (DAPO's
  dynamic sampling drops such groups too); an update with no sample left takes no
  optimizer step;
- each episode counts once, however long it is: a step of an episode of length L weighs
  1 / L (``episode_mean``), so long failed episodes do not dominate the loss.

Group advantages come normalized per group (GRPO) or are differences of returns (RLOO),
so the trainer does not normalize them again per minibatch.

A light module (torch is imported by the estimators when they run), so that the settings
can name the estimators without loading torch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch


@dataclass(frozen=True)
class Advantages:
    """What an estimator gives the update, all (T, N) like the rollout."""

    advantages: torch.Tensor
    returns: torch.Tensor
    """Value-head targets (GAE); the advantages themselves without a critic (unused)."""
    weights: torch.Tensor | None = None
    """Per-sample loss weights (None: every valid sample weighs 1); 0 drops a sample."""
    metrics: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Estimator:
    """One advantage estimator."""

    name: str
    summary: str
    needs_critic: bool
    """Trains the value head (else it is neither trained nor reported)."""
    episodes: bool
    """Needs batches of complete episodes in same-seed groups (:func:`collect_episodes`)."""
    normalized: bool
    """Its advantages need no per-minibatch normalization."""
    compute: Callable[[Any, Any], Advantages]


def gae(rollout: Any, config: Any) -> Advantages:
    """GAE advantages and returns of a rollout; a timeout ends the return unless
    ``config.bootstrap_truncation``."""
    from vlmagent.ppo.gae import compute_gae

    ends = rollout.terminated
    if not config.bootstrap_truncation:
        ends = rollout.terminated | rollout.truncated
    adv, ret = compute_gae(rollout.rewards, rollout.values, ends, rollout.truncated,
                           rollout.next_value, valid=rollout.valid, gamma=config.gamma,
                           lam=config.gae_lambda)
    return Advantages(adv, ret)


def _group_estimate(rollout: Any, config: Any, episode_part: str, steps: bool) -> Advantages:
    import torch

    from vlmagent.ppo import group

    valid, groups = rollout.valid, rollout.groups
    returns = group.episode_returns(rollout.rewards, valid)  # (N,)
    if episode_part == "rloo":
        ep_adv = group.rloo_advantages(returns, groups)
    else:
        ep_adv = group.grpo_advantages(returns, groups, scale=config.group_scale)
    adv = ep_adv.view(1, -1).expand(valid.shape) * valid.double()  # (T, N)
    metrics: dict[str, float] = {}
    if steps:
        rtg = group.returns_to_go(rollout.rewards, valid, config.gamma)
        step_adv, seen = group.step_group_advantages(rtg, rollout.step_keys, valid, groups,
                                                     scale=config.group_scale)
        adv = adv + config.step_weight * step_adv
        metrics.update(step_grouped=seen.grouped_share, step_group_size=seen.mean_size)
    zero = group.zero_groups(adv, valid, groups)  # (N,)
    lengths = group.episode_lengths(valid).clamp(min=1).double()  # (N,)
    per_step = 1.0 / lengths if config.episode_mean else torch.ones_like(lengths)
    weights = valid.double() * per_step.view(1, -1)
    if config.drop_zero_groups:
        weights = weights * (~zero).double().view(1, -1)
    metrics["groups_zero"] = float(zero.double().sum() / zero.numel()) if zero.numel() else 0.0
    adv = adv.float()
    return Advantages(adv, adv, weights.float(), metrics)


ESTIMATORS: dict[str, Estimator] = {
    e.name: e
    for e in (
        Estimator("gae", "GAE with the value head as the baseline (the paper's PPO)",
                  True, False, False, gae),
        Estimator("grpo", "episode return minus its group's mean, over the group's std",
                  False, True, True, lambda r, c: _group_estimate(r, c, "grpo", False)),
        Estimator("rloo", "episode return minus the mean of its group's other returns",
                  False, True, True, lambda r, c: _group_estimate(r, c, "rloo", False)),
        Estimator("gigpo", "grpo plus step_weight x (return-to-go minus the mean over "
                  "the group's steps from the same state)",
                  False, True, True, lambda r, c: _group_estimate(r, c, "grpo", True)),
    )
}
