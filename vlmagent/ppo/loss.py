"""The pieces of the PPO loss, as small pure functions (CleanRL's names).

Departures from CleanRL's inline code: the pieces are separate functions so they can be
unit-tested; advantage normalization of a single-sample minibatch returns zeros instead
of NaN (``std`` of one number is undefined); explained variance of constant returns is
``nan`` (CleanRL's ``np.nan``), which the trainer writes as ``null``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch


class PolicyLoss(NamedTuple):
    """Clipped surrogate loss and its diagnostics (all 0-dim tensors)."""

    pg_loss: torch.Tensor
    approx_kl: torch.Tensor
    """``((ratio - 1) - logratio).mean()``, the low-variance KL estimator (detached)."""
    old_approx_kl: torch.Tensor
    """``(-logratio).mean()`` (detached)."""
    clipfrac: torch.Tensor
    """Fraction of samples whose ratio left ``[1 - clip, 1 + clip]`` (detached)."""


def normalize_advantages(advantages: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Zero mean, unit std over the (mini)batch. A single sample becomes 0."""
    if advantages.numel() < 2:
        return advantages - advantages.mean()
    return (advantages - advantages.mean()) / (advantages.std() + eps)


def weighted_mean(x: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """``x.mean()``, or ``sum(w * x) / sum(w)`` with per-sample ``weights``."""
    if weights is None:
        return x.mean()
    return (x * weights).sum() / weights.sum().clamp(min=1e-12)


def policy_loss(
    newlogprob: torch.Tensor,
    oldlogprob: torch.Tensor,
    advantages: torch.Tensor,
    clip_coef: float,
    weights: torch.Tensor | None = None,
) -> PolicyLoss:
    """PPO's clipped surrogate: ``max(-A * ratio, -A * clip(ratio, 1 - c, 1 + c)).mean()``
    (a ``weights``-weighted mean when given: the group estimators' per-episode weights)."""
    logratio = newlogprob - oldlogprob
    ratio = logratio.exp()
    pg_loss1 = -advantages * ratio
    pg_loss2 = -advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)
    pg_loss = weighted_mean(torch.max(pg_loss1, pg_loss2), weights)
    with torch.no_grad():
        old_approx_kl = (-logratio).mean()
        approx_kl = ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1.0).abs() > clip_coef).float().mean()
    return PolicyLoss(pg_loss, approx_kl, old_approx_kl, clipfrac)


def value_loss(
    newvalue: torch.Tensor,
    oldvalue: torch.Tensor,
    returns: torch.Tensor,
    clip_coef: float,
    clip_vloss: bool = True,
) -> torch.Tensor:
    """``0.5 * (V - R)^2``, or with ``clip_vloss`` the max of it and the loss of the value
    clipped to ``oldvalue +- clip_coef`` (PPO2's value clipping)."""
    v_loss_unclipped = (newvalue - returns) ** 2
    if not clip_vloss:
        return 0.5 * v_loss_unclipped.mean()
    v_clipped = oldvalue + torch.clamp(newvalue - oldvalue, -clip_coef, clip_coef)
    v_loss_clipped = (v_clipped - returns) ** 2
    return 0.5 * torch.max(v_loss_unclipped, v_loss_clipped).mean()


def entropy_loss(entropy: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Mean entropy (weighted like the policy loss); the total loss subtracts ``ent_coef``
    times it (a bonus)."""
    return weighted_mean(entropy, weights)


def explained_variance(y_pred: torch.Tensor, y_true: torch.Tensor) -> float:
    """``1 - Var[y_true - y_pred] / Var[y_true]`` (population variances); ``nan`` when
    ``y_true`` is constant."""
    y_pred = y_pred.detach().double().flatten()
    y_true = y_true.detach().double().flatten()
    if y_true.numel() == 0:
        return float("nan")
    var_y = y_true.var(unbiased=False)
    if var_y == 0:
        return float("nan")
    return float(1 - (y_true - y_pred).var(unbiased=False) / var_y)
