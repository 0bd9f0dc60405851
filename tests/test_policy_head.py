"""The residual policy head (``--policy-head``) and its mixture (``--policy-mix``)."""

from __future__ import annotations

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


def test_without_a_floor_the_head_is_a_residual_on_the_scores():
    g = torch.Generator().manual_seed(0)
    scores, head = torch.randn(3, 5, generator=g) * 4, torch.randn(3, 5, generator=g)
    torch.testing.assert_close(mixed_logits(scores, head), scores + head)
    torch.testing.assert_close(mixed_logits(scores, head, 0.0, 0.0), scores + head)


def test_ruled_out_actions_get_the_floor_and_the_mixture_reference():
    scores = torch.tensor([[-2.0, -7.0, -124.0, -60.0], [-1.0, -3.0, -4.0, -9.0]])
    g = torch.Generator().manual_seed(1)
    head = torch.randn(2, 4, generator=g)
    floor, mix = 12.0, 0.2
    got = torch.softmax(mixed_logits(scores, head, mix, floor), -1)
    # Row 0: actions 2 and 3 are ruled out (more than 12 below the best).
    lifted = torch.tensor([-2.0, -7.0, -14.0, -14.0]) + head[0]
    explore = torch.zeros(4)
    explore[2:] = torch.softmax(head[0, 2:], -1)
    want0 = (1 - mix) * torch.softmax(lifted, -1) + mix * explore
    torch.testing.assert_close(got[0], want0)
    # Row 1: nothing ruled out: exactly the residual policy, no exploration share.
    torch.testing.assert_close(got[1], torch.softmax(scores[1] + head[1], -1))
    # Each ruled-out action is tried from the start: mix / (their number) at least.
    start = torch.softmax(mixed_logits(scores, torch.zeros(2, 4), mix, floor), -1)
    assert float(start[0, 2:].min()) >= mix / 2 - 1e-7


def test_the_head_learns_a_ruled_out_action():
    scores = torch.tensor([[0.0] + [-120.0] * 6])
    head = torch.zeros(1, 7, requires_grad=True)
    torch.log_softmax(mixed_logits(scores, head, 0.1, 12.0), -1)[0, 3].backward()
    assert head.grad[0, 3] > 0.5 and torch.isfinite(head.grad).all()
    # With the floor the head needs +12 nats, not +120, to match the best action.
    lifted = mixed_logits(scores, torch.tensor([[0.0, 0.0, 0.0, 12.0, 0.0, 0.0, 0.0]]), 0.0,
                          12.0)
    p = torch.softmax(lifted, -1)
    assert p[0, 3] == pytest.approx(p[0, 0])


def test_an_untrained_head_is_the_zero_shot_policy_and_starting_policy_drops_it(
        tiny_idefics_dir):
    plain = agent(tiny_idefics_dir)
    headed = agent(tiny_idefics_dir, policy_head=True)
    mixed = agent(tiny_idefics_dir, policy_head=True, policy_mix=0.1, prior_floor=1e-3)
    o = obs()
    with torch.no_grad():
        p0 = plain.action_probs(o)
        torch.testing.assert_close(headed.action_probs(o), p0, atol=1e-7, rtol=0)
        # With a floor that rules actions out, the start is not the zero-shot policy any
        # more (ruled-out actions are lifted and explored); its starting policy is.
        assert not torch.allclose(mixed.action_probs(o), p0)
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
    ag = agent(tiny_idefics_dir, policy_head=True, policy_mix=0.05, prior_floor=2.0)
    with torch.no_grad():
        for p in ag.policy_head.parameters():
            p.normal_()
    ag.save_weights(tmp_path)
    assert (tmp_path / POLICY_HEAD_FILE).is_file()
    other = agent(tiny_idefics_dir, policy_head=True, policy_mix=0.05, prior_floor=2.0)
    other.load_weights(tmp_path)
    with torch.no_grad():
        assert torch.equal(other.action_probs(obs()), ag.action_probs(obs()))
    (tmp_path / POLICY_HEAD_FILE).unlink()
    with pytest.raises(VlmAgentError, match="no policy head"):
        other.load_weights(tmp_path)


@pytest.mark.parametrize(("kw", "match"), [
    ({"policy_mix": 0.1}, "needs the prior floor"),
    ({"policy_head": True, "policy_mix": 0.1}, "needs the prior floor"),
    ({"policy_head": True, "policy_mix": 1.0}, r"policy_mix must be in \[0, 1\)"),
    ({"policy_head": True, "policy_mix": -0.1}, r"policy_mix must be in \[0, 1\)"),
    ({"policy_head": True, "policy": "generate"}, "does not go with --policy generate"),
    ({"prior_floor": 6.0}, "prior_floor needs the policy head"),
    ({"policy_head": True, "prior_floor": -1.0}, "prior_floor must be a number >= 0"),
])
def test_bad_head_settings_are_user_errors(kw, match):
    with pytest.raises(VlmAgentError, match=match):
        VLMConfig(**kw)
