"""The Nature-CNN actor-critic: shapes, CleanRL init, every parameter trained, weights I/O."""

import numpy as np
import pytest
import torch

from vlmagent.agents.cnn import WEIGHTS_FILE, CNNAgent
from vlmagent.errors import VlmAgentError

ACTIONS = ["move forward", "pick up", "move left", "move right", "move back"]


def images(batch, size, seed=0):
    rng = np.random.default_rng(seed)
    return {"image": rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8),
            "text": ["unused"] * batch}


@pytest.mark.parametrize("env_size", [40, 64, 224])
def test_any_env_image_size_gives_logits_and_values(env_size):
    torch.manual_seed(0)
    agent = CNNAgent(ACTIONS, image_size=64)
    logits, values = agent.policy(images(3, env_size))
    assert logits.shape == (3, 5)
    assert values.shape == (3,)
    actions, logprob, value = agent.act(images(3, env_size))
    assert actions.shape == (3,) and ((actions >= 0) & (actions < 5)).all()
    assert torch.allclose(logprob, torch.log_softmax(logits, -1).gather(1, actions[:, None])[:, 0])


def test_cleanrl_init_starts_near_uniform():
    torch.manual_seed(0)
    agent = CNNAgent(ACTIONS)
    probs = agent.action_probs(images(8, 64))
    # Actor head gain 0.01: the initial policy is almost uniform.
    assert (probs - 0.2).abs().max() < 0.01
    assert agent.actor.bias.abs().max() == 0 and agent.critic.bias.abs().max() == 0
    # Orthogonal rows: W W^T = gain^2 I for the (A, hidden) actor matrix.
    w = agent.actor.weight.detach()
    assert torch.allclose(w @ w.T, 1e-4 * torch.eye(5), atol=1e-7)


def test_every_parameter_is_in_exactly_one_group_and_gets_gradients():
    torch.manual_seed(0)
    agent = CNNAgent(ACTIONS, image_size=40, hidden_size=32)
    groups = agent.trainable_groups()
    grouped = [id(p) for ps in groups.values() for p in ps]
    assert sorted(grouped) == sorted(id(p) for p in agent.parameters())
    assert len(set(grouped)) == len(grouped)
    assert {id(p) for p in agent.actor.parameters()} <= {id(p) for p in groups["policy"]}
    assert {id(p) for p in groups["value"]} == {id(p) for p in agent.critic.parameters()}
    logprob, entropy, value = agent.evaluate_actions(images(4, 40), torch.tensor([0, 1, 2, 3]))
    (logprob.sum() + entropy.sum() + value.sum()).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.parameters())


def test_save_load_round_trip_gives_identical_probabilities(tmp_path):
    torch.manual_seed(0)
    agent = CNNAgent(ACTIONS, image_size=40, hidden_size=32)
    agent.save_weights(tmp_path)
    assert (tmp_path / WEIGHTS_FILE).is_file()
    torch.manual_seed(1)
    other = CNNAgent.from_description(agent.describe())
    obs = images(6, 40)
    assert not torch.equal(other.action_probs(obs), agent.action_probs(obs))
    other.load_weights(tmp_path)
    assert torch.equal(other.action_probs(obs), agent.action_probs(obs))
    assert torch.equal(other.policy(obs)[1], agent.policy(obs)[1])


def test_describe_has_the_settings():
    d = CNNAgent(ACTIONS, image_size=48, hidden_size=16).describe()
    assert d == {"kind": "cnn", "action_names": ACTIONS, "image_size": 48, "hidden_size": 16}


def test_bad_settings_and_weights_are_user_errors(tmp_path):
    with pytest.raises(VlmAgentError, match="at least 36"):
        CNNAgent(ACTIONS, image_size=16)
    agent = CNNAgent(ACTIONS, image_size=40, hidden_size=32)
    with pytest.raises(VlmAgentError, match="missing CNN weights"):
        agent.load_weights(tmp_path)
    CNNAgent(ACTIONS[:4], image_size=40, hidden_size=32).save_weights(tmp_path)
    with pytest.raises(VlmAgentError, match="cannot load CNN weights") as info:
        agent.load_weights(tmp_path)
    assert "\n" not in str(info.value)
