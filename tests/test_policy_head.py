"""The residual policy head (``--policy-head``) and its mixture (``--policy-mix``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vlmagent.agents.heads import POLICY_HEAD_FILE, policy_head_parameters, policy_logits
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


def test_the_head_is_a_residual_on_the_scores():
    g = torch.Generator().manual_seed(0)
    scores, head = torch.randn(3, 5, generator=g) * 4, torch.randn(3, 5, generator=g)
    torch.testing.assert_close(policy_logits(scores, head), scores + head)
    # A cutoff no score is below changes nothing.
    torch.testing.assert_close(policy_logits(scores, head, 100.0), scores + head)


def test_unknown_actions_are_scored_as_the_average_known_action():
    scores = torch.tensor([[-2.0, -7.0, -124.0, -60.0], [-1.0, -3.0, -4.0, -9.0]],
                          dtype=torch.float64)
    head = torch.zeros(2, 4, dtype=torch.float64)
    got = policy_logits(scores, head, 12.0)
    # Row 0: actions 2 and 3 are unknown (more than 12 below the best): each gets the log
    # of the mean probability of the known ones, exp(-2) and exp(-7).
    average = math.log((math.exp(-2.0) + math.exp(-7.0)) / 2)
    torch.testing.assert_close(got[0], torch.tensor([-2.0, -7.0, average, average],
                                                    dtype=torch.float64))
    # Row 1: nothing unknown: untouched.
    torch.testing.assert_close(got[1], scores[1])
    # Only the best known: unknown actions are as likely as it.
    alone = policy_logits(torch.tensor([[0.0, -50.0, -80.0]]), torch.zeros(1, 3), 12.0)
    torch.testing.assert_close(torch.softmax(alone, -1), torch.full((1, 3), 1 / 3))


def test_the_head_learns_an_unknown_action():
    scores = torch.tensor([[0.0, -3.0] + [-120.0] * 5])
    head = torch.zeros(1, 7, requires_grad=True)
    p = torch.softmax(policy_logits(scores, head, 12.0), -1)
    assert float(p[0, 3].detach()) > 0.05  # tried from the start (it was e^-120)
    torch.log(p[0, 3]).backward()
    assert head.grad[0, 3] > 0.5 and torch.isfinite(head.grad).all()


def test_an_untrained_head_is_the_zero_shot_policy_and_starting_policy_drops_it(
        tiny_idefics_dir):
    plain = agent(tiny_idefics_dir)
    headed = agent(tiny_idefics_dir, policy_head=True)
    cut = agent(tiny_idefics_dir, policy_head=True, prior_cutoff=1e-3)
    o = obs()
    with torch.no_grad():
        p0 = plain.action_probs(o)
        torch.testing.assert_close(headed.action_probs(o), p0, atol=1e-7, rtol=0)
        # A cutoff that takes actions as unknown changes the start (they are lifted); the
        # starting policy is still the zero-shot one.
        assert not torch.allclose(cut.action_probs(o), p0)
        with cut.starting_policy():
            torch.testing.assert_close(cut.action_probs(o), p0, atol=1e-7, rtol=0)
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
    ag = agent(tiny_idefics_dir, policy_head=True, prior_cutoff=2.0)
    with torch.no_grad():
        for p in ag.policy_head.parameters():
            p.normal_()
    ag.save_weights(tmp_path)
    assert (tmp_path / POLICY_HEAD_FILE).is_file()
    other = agent(tiny_idefics_dir, policy_head=True, prior_cutoff=2.0)
    other.load_weights(tmp_path)
    with torch.no_grad():
        assert torch.equal(other.action_probs(obs()), ag.action_probs(obs()))
    (tmp_path / POLICY_HEAD_FILE).unlink()
    with pytest.raises(VlmAgentError, match="no policy head"):
        other.load_weights(tmp_path)


@pytest.mark.parametrize(("kw", "match"), [
    ({"prior_cutoff": 12.0}, "prior_cutoff needs the policy head"),
    ({"policy_head": True, "prior_cutoff": -1.0}, "prior_cutoff must be a number >= 0"),
    ({"policy_head": True, "policy": "generate"}, "does not go with --policy generate"),
])
def test_bad_head_settings_are_user_errors(kw, match):
    with pytest.raises(VlmAgentError, match=match):
        VLMConfig(**kw)
