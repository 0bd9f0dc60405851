"""The residual policy head (``--policy-head``) and its mixture (``--policy-mix``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vlmagent.agents.heads import POLICY_HEAD_FILE, mixed_logits, policy_head_parameters
from vlmagent.agents.vlm import VLMAgent, VLMConfig
from vlmagent.errors import VlmAgentError

ACTIONS = ["move forward", "pick up", "move left", "move right", "move back"]
TEXTS = (
    "My mission is: get a yellow key.\nI see:\n- a red key 1 step ahead of me",
    "I see:\n- a wall 1 step to my north\n- a trap 1 step to my east",
)


def obs() -> dict:
    img = np.random.RandomState(0).randint(0, 256, (len(TEXTS), 48, 48, 3), dtype=np.uint8)
    return {"image": img, "text": TEXTS}


def agent(model_dir, **kw) -> VLMAgent:
    return VLMAgent.from_config(VLMConfig(model=str(model_dir), lora_r=4, **kw), ACTIONS)


def test_mixed_logits_is_the_log_of_the_probability_mixture():
    g = torch.Generator().manual_seed(0)
    scores, head = torch.randn(3, 5, generator=g) * 4, torch.randn(3, 5, generator=g)
    torch.testing.assert_close(mixed_logits(scores, head, 0.0), scores + head)
    mix = 0.2
    want = ((1 - mix) * torch.softmax(scores + head, -1) + mix * torch.softmax(head, -1))
    got = torch.softmax(mixed_logits(scores, head, mix), -1)
    torch.testing.assert_close(got, want)
    # A score that makes an action all but impossible: the head's share keeps it possible.
    dead = torch.tensor([[0.0, -200.0, -200.0, -200.0, -200.0]])
    p = torch.softmax(mixed_logits(dead, torch.zeros(1, 5), mix), -1)
    assert float(p.min()) >= mix / 5 - 1e-7
    # ... and its gradient reaches the head's logit of that action.
    head = torch.zeros(1, 5, requires_grad=True)
    torch.log_softmax(mixed_logits(dead, head, mix), -1)[0, 3].backward()
    assert head.grad[0, 3] > 0.5


def test_an_untrained_head_is_the_zero_shot_policy_and_starting_policy_drops_it(
        tiny_idefics_dir):
    plain = agent(tiny_idefics_dir)
    headed = agent(tiny_idefics_dir, policy_head=True)
    mixed = agent(tiny_idefics_dir, policy_head=True, policy_mix=0.1)
    o = obs()
    with torch.no_grad():
        p0 = plain.action_probs(o)
        torch.testing.assert_close(headed.action_probs(o), p0, atol=1e-7, rtol=0)
        # The mixture is a uniform share at the start; its starting policy is zero-shot.
        torch.testing.assert_close(mixed.action_probs(o), 0.9 * p0 + 0.1 / 5, atol=1e-6,
                                   rtol=0)
        with mixed.starting_policy():
            torch.testing.assert_close(mixed.action_probs(o), p0, atol=1e-7, rtol=0)
        torch.nn.init.normal_(headed.policy_head.net[-1].weight)
        moved = headed.action_probs(o)
        assert not torch.allclose(moved, p0)
        with headed.starting_policy():
            torch.testing.assert_close(headed.action_probs(o), p0, atol=1e-7, rtol=0)
        torch.testing.assert_close(headed.action_probs(o), moved)


def test_the_head_is_its_own_optimizer_group_and_trains(tiny_idefics_dir):
    ag = agent(tiny_idefics_dir, policy_head=True)
    groups = ag.trainable_groups()
    assert set(groups) == {"policy", "head", "value"}
    n = sum(p.numel() for p in groups["head"])
    assert n == policy_head_parameters(ag.scorer.hidden_size, len(ACTIONS))
    logits, _ = ag.policy(obs())
    torch.log_softmax(logits, -1)[:, 2].sum().backward()
    assert all(p.grad is not None for p in groups["head"])
    assert ag.policy_head.net[-1].weight.grad.abs().sum() > 0
    # Through the head's input, the adapters get the gradient too (shared trunk).
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in groups["policy"])


def test_save_load_round_trip_with_the_head(tiny_idefics_dir, tmp_path):
    ag = agent(tiny_idefics_dir, policy_head=True, policy_mix=0.05)
    with torch.no_grad():
        for p in ag.policy_head.parameters():
            p.normal_()
    ag.save_weights(tmp_path)
    assert (tmp_path / POLICY_HEAD_FILE).is_file()
    other = agent(tiny_idefics_dir, policy_head=True, policy_mix=0.05)
    other.load_weights(tmp_path)
    with torch.no_grad():
        assert torch.equal(other.action_probs(obs()), ag.action_probs(obs()))
    (tmp_path / POLICY_HEAD_FILE).unlink()
    with pytest.raises(VlmAgentError, match="no policy head"):
        other.load_weights(tmp_path)


@pytest.mark.parametrize(("kw", "match"), [
    ({"policy_mix": 0.1}, "needs the policy head"),
    ({"policy_head": True, "policy_mix": 1.0}, r"policy_mix must be in \[0, 1\)"),
    ({"policy_head": True, "policy_mix": -0.1}, r"policy_mix must be in \[0, 1\)"),
    ({"policy_head": True, "policy": "generate"}, "does not go with --policy generate"),
    ({"prior_floor": 6.0}, "prior_floor needs the policy head"),
    ({"policy_head": True, "prior_floor": -1.0}, "prior_floor must be a number >= 0"),
])
def test_bad_head_settings_are_user_errors(kw, match):
    with pytest.raises(VlmAgentError, match=match):
        VLMConfig(**kw)


def test_the_mixture_floor_in_numbers():
    # The floor per action is mix / A: with 7 native actions and mix 0.1, 1.4% each.
    p = torch.softmax(mixed_logits(torch.tensor([[0.0] + [-120.0] * 6]), torch.zeros(1, 7),
                                   0.1), -1)
    assert math.isclose(float(p[0, 1]), 0.1 / 7, rel_tol=1e-5)


def test_the_prior_floor_raises_ruled_out_actions_to_best_minus_floor():
    scores = torch.tensor([[-2.0, -7.0, -124.0, -60.0]])
    head = torch.zeros(1, 4, requires_grad=True)
    got = mixed_logits(scores, head, 0.0, floor=6.0)
    torch.testing.assert_close(got, torch.tensor([[-2.0, -7.0, -8.0, -8.0]]))
    # The head now needs +6 nats, not +122, to make a ruled-out action as likely as the best.
    lifted = mixed_logits(scores, torch.tensor([[0.0, 0.0, 6.0, 0.0]]), 0.0, floor=6.0)
    assert torch.softmax(lifted, -1)[0, 2] == pytest.approx(torch.softmax(lifted, -1)[0, 0])
    torch.log_softmax(got, -1)[0, 2].backward()
    assert head.grad[0, 2] > 0.9
    # Scores within the floor are left as they are.
    torch.testing.assert_close(mixed_logits(scores[:, :2], torch.zeros(1, 2), 0.0, 6.0),
                               scores[:, :2])
