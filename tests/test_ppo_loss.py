"""PPO loss pieces against hand-computed values."""

import math

import pytest
import torch

from vlmagent.ppo.loss import (
    entropy_loss,
    explained_variance,
    normalize_advantages,
    policy_loss,
    value_loss,
)


def test_clipped_surrogate_values_and_diagnostics():
    ratios = [1.5, 0.5, 1.05]
    new = torch.tensor([math.log(r) for r in ratios], requires_grad=True)
    old = torch.zeros(3)
    adv = torch.tensor([1.0, -1.0, 2.0])
    out = policy_loss(new, old, adv, clip_coef=0.2)
    # pg_loss1 = -A * ratio = (-1.5, 0.5, -2.1); pg_loss2 = -A * clip = (-1.2, 0.8, -2.1)
    assert out.pg_loss.item() == pytest.approx((-1.2 + 0.8 - 2.1) / 3)
    assert out.clipfrac.item() == pytest.approx(2 / 3)
    kl = sum((r - 1) - math.log(r) for r in ratios) / 3
    assert out.approx_kl.item() == pytest.approx(kl)
    assert out.old_approx_kl.item() == pytest.approx(-sum(math.log(r) for r in ratios) / 3)
    out.pg_loss.backward()
    # Clipped samples pass no gradient; the unclipped one gets d(-A * ratio)/dlogp / 3.
    assert new.grad.tolist() == pytest.approx([0.0, 0.0, -2.0 * 1.05 / 3])


def test_surrogate_at_ratio_one_is_minus_mean_advantage():
    logp = torch.tensor([-1.0, -2.0, -0.5])
    adv = torch.tensor([0.5, -1.5, 2.0])
    out = policy_loss(logp, logp.clone(), adv, clip_coef=0.1)
    assert out.pg_loss.item() == pytest.approx(-adv.mean().item())
    assert out.approx_kl.item() == 0
    assert out.clipfrac.item() == 0


def test_value_loss_clipped_and_unclipped():
    new = torch.tensor([1.0, 3.0])
    old = torch.tensor([0.0, 2.9])
    returns = torch.tensor([2.0, 2.0])
    # unclipped (1, 1); v_clipped = (0.2, 3.0) -> (3.24, 1.0); max -> (3.24, 1.0)
    assert value_loss(new, old, returns, 0.2, clip_vloss=True).item() == pytest.approx(0.5 * 4.24 / 2)
    assert value_loss(new, old, returns, 0.2, clip_vloss=False).item() == pytest.approx(0.5)


def test_entropy_loss_is_the_mean():
    assert entropy_loss(torch.tensor([0.5, 1.5, 1.0])).item() == pytest.approx(1.0)


def test_normalize_advantages():
    assert normalize_advantages(torch.tensor([1.0, 2.0, 3.0])).tolist() == pytest.approx(
        [-1.0, 0.0, 1.0], abs=1e-6
    )
    # One sample has no spread: zero, not NaN.
    assert normalize_advantages(torch.tensor([5.0])).tolist() == [0.0]


@pytest.mark.parametrize(
    "pred,true,expected",
    [
        ([1, 2, 3], [1, 2, 3], 1.0),
        ([0, 0, 0], [1, 2, 3], 0.0),
        ([1, 2, 4], [1, 2, 3], 2 / 3),
        ([3, 2, 1], [1, 2, 3], -3.0),
    ],
)
def test_explained_variance(pred, true, expected):
    ev = explained_variance(torch.tensor(pred, dtype=torch.float32), torch.tensor(true, dtype=torch.float32))
    assert ev == pytest.approx(expected)


def test_explained_variance_of_constant_returns_is_nan():
    assert math.isnan(explained_variance(torch.tensor([1.0, 2.0]), torch.tensor([3.0, 3.0])))
