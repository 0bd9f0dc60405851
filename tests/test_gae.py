"""GAE against hand-derived values: plain chains, termination, truncation (bootstrapped
from the final observation's value) and gymnasium's next-step autoreset steps."""

import pytest
import torch

from vlmagent.ppo.gae import compute_gae, valid_mask

GAMMA_LAMBDA = [(0.99, 0.95), (0.5, 1.0), (1.0, 0.0), (0.9, 0.5), (0.0, 0.7)]


def col(*xs):
    """A (T, 1) tensor."""
    return torch.tensor(xs, dtype=torch.float32).view(-1, 1)


def flags(*xs):
    return torch.tensor(xs, dtype=torch.bool).view(-1, 1)


def test_literal_values_without_episode_end():
    # gamma = lambda = 0.5: delta = (1 + .5 - .5, 0 + 0 - 1, 2 + 1 - 0) = (1, -1, 3)
    # A2 = 3, A1 = -1 + .25 * 3 = -.25, A0 = 1 + .25 * -.25 = .9375
    adv, ret = compute_gae(
        col(1, 0, 2), col(0.5, 1.0, 0.0), flags(0, 0, 0), flags(0, 0, 0), torch.tensor([2.0]),
        gamma=0.5, lam=0.5,
    )
    assert adv.flatten().tolist() == pytest.approx([0.9375, -0.25, 3.0])
    assert ret.flatten().tolist() == pytest.approx([1.4375, 0.75, 3.0])


@pytest.mark.parametrize("gamma,lam", GAMMA_LAMBDA)
def test_chain_without_episode_end(gamma, lam):
    r, v, nv = [1.0, 0.0, 2.0], [0.5, 1.0, 0.0], 2.0
    d2 = r[2] + gamma * nv - v[2]
    d1 = r[1] + gamma * v[2] - v[1]
    d0 = r[0] + gamma * v[1] - v[0]
    a2 = d2
    a1 = d1 + gamma * lam * a2
    a0 = d0 + gamma * lam * a1
    adv, ret = compute_gae(
        col(*r), col(*v), flags(0, 0, 0), flags(0, 0, 0), torch.tensor([nv]), gamma=gamma, lam=lam
    )
    assert adv.flatten().tolist() == pytest.approx([a0, a1, a2])
    assert ret.flatten().tolist() == pytest.approx([a0 + v[0], a1 + v[1], a2 + v[2]])


# Step 1 ends an episode; step 2 is gymnasium's autoreset step (taken from the final
# observation, whose value is v[2]); step 3 is the first step of the new episode.
R = [0.3, 1.0, 0.0, 0.5]
V = [0.2, 0.7, 0.9, 0.4]
NV = 0.6


@pytest.mark.parametrize("gamma,lam", GAMMA_LAMBDA)
@pytest.mark.parametrize("end", ["terminated", "truncated", "both"])
def test_episode_end_inside_the_rollout(gamma, lam, end):
    term = flags(0, end in ("terminated", "both"), 0, 0)
    trunc = flags(0, end in ("truncated", "both"), 0, 0)
    valid = valid_mask(term, trunc, torch.tensor([False]))
    assert valid.flatten().tolist() == [True, True, False, True]

    a3 = R[3] + gamma * NV - V[3]
    if end == "truncated":
        a1 = R[1] + gamma * V[2] - V[1]  # bootstrap from the final observation
    else:
        a1 = R[1] - V[1]  # termination wins over truncation
    a0 = R[0] + gamma * V[1] - V[0] + gamma * lam * a1
    adv, ret = compute_gae(
        col(*R), col(*V), term, trunc, torch.tensor([NV]), valid=valid, gamma=gamma, lam=lam
    )
    assert adv.flatten().tolist() == pytest.approx([a0, a1, 0.0, a3])
    # The autoreset step's return is its own value: its value loss would be zero, and
    # the trainer drops it anyway.
    assert ret.flatten().tolist() == pytest.approx([a0 + V[0], a1 + V[1], V[2], a3 + V[3]])


@pytest.mark.parametrize("gamma,lam", GAMMA_LAMBDA)
@pytest.mark.parametrize("end", ["terminated", "truncated"])
def test_episode_end_on_the_last_step(gamma, lam, end):
    term, trunc = flags(0, end == "terminated"), flags(0, end == "truncated")
    a1 = R[1] + (gamma * NV if end == "truncated" else 0.0) - V[1]
    a0 = R[0] + gamma * V[1] - V[0] + gamma * lam * a1
    adv, _ = compute_gae(
        col(*R[:2]), col(*V[:2]), term, trunc, torch.tensor([NV]), gamma=gamma, lam=lam
    )
    assert adv.flatten().tolist() == pytest.approx([a0, a1])


@pytest.mark.parametrize("gamma,lam", GAMMA_LAMBDA)
def test_rollout_starting_on_an_autoreset_step(gamma, lam):
    # The previous rollout ended with a done, so step 0 here is the autoreset step.
    term, trunc = flags(0, 0, 0), flags(0, 0, 0)
    valid = valid_mask(term, trunc, torch.tensor([True]))
    assert valid.flatten().tolist() == [False, True, True]
    a2 = R[2] + gamma * NV - V[2]
    a1 = R[1] + gamma * V[2] - V[1] + gamma * lam * a2
    adv, _ = compute_gae(
        col(*R[:3]), col(*V[:3]), term, trunc, torch.tensor([NV]), valid=valid,
        gamma=gamma, lam=lam,
    )
    assert adv.flatten().tolist() == pytest.approx([0.0, a1, a2])


def test_envs_are_independent_columns():
    gamma, lam = 0.9, 0.8
    rewards = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    values = torch.tensor([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]])
    term = torch.tensor([[False, True], [False, False], [True, False]])
    trunc = torch.zeros(3, 2, dtype=torch.bool)
    nv = torch.tensor([0.7, 0.8])
    valid = valid_mask(term, trunc, torch.tensor([False, False]))
    adv, _ = compute_gae(rewards, values, term, trunc, nv, valid=valid, gamma=gamma, lam=lam)
    for n in range(2):
        one, _ = compute_gae(
            rewards[:, n : n + 1], values[:, n : n + 1], term[:, n : n + 1], trunc[:, n : n + 1],
            nv[n : n + 1], valid=valid[:, n : n + 1], gamma=gamma, lam=lam,
        )
        assert torch.allclose(adv[:, n : n + 1], one)
    # env 1 terminated at step 0, so step 1 is its autoreset step.
    assert adv[1, 1] == 0
    assert adv[0, 1] == pytest.approx(1.0 - 0.2)


def test_lambda_one_is_the_discounted_return_minus_value():
    gamma = 0.9
    r = [1.0, 2.0, 3.0]
    v = [0.5, -0.5, 0.25]
    nv = 4.0
    adv, ret = compute_gae(
        col(*r), col(*v), flags(0, 0, 0), flags(0, 0, 0), torch.tensor([nv]), gamma=gamma, lam=1.0
    )
    mc = [r[0] + gamma * r[1] + gamma**2 * r[2] + gamma**3 * nv,
          r[1] + gamma * r[2] + gamma**2 * nv,
          r[2] + gamma * nv]
    assert ret.flatten().tolist() == pytest.approx(mc)
