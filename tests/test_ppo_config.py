"""PPO config presets and validation."""

import dataclasses

import pytest

from vlmagent.errors import VlmAgentError
from vlmagent.ppo.config import PPOConfig, preset, preset_names


def test_paper_preset_is_the_papers_settings():
    c = preset("paper", "vlm")
    assert (c.lr, c.value_lr, c.num_envs, c.num_steps) == (1e-5, 1e-5, 4, 128)
    assert (c.gamma, c.gae_lambda, c.clip_coef, c.update_epochs) == (0.99, 0.95, 0.1, 1)
    assert (c.num_minibatches, c.grad_accum, c.ent_coef, c.vf_coef) == (128, 4, 0.01, 0.5)
    assert (c.max_grad_norm, c.total_steps) == (0.5, 400_000)


def test_default_presets():
    cpu = preset("default", "vlm")
    assert cpu.total_steps < preset("paper", "vlm").total_steps
    assert _rollout_samples(cpu) == cpu.batch_size
    cnn = preset("default", "cnn")
    assert (cnn.lr, cnn.total_steps) == (1e-4, 100_000)
    assert preset_names("vlm") == ["paper", "default"]
    assert preset("default", "random") == cnn


def _rollout_samples(config: PPOConfig) -> int:
    """Transitions in one rollout of ``config`` (a random agent on small FrozenLakes)."""
    from vlmagent.agents.random import RandomAgent
    from vlmagent.envs import action_names, make_vec_env
    from vlmagent.ppo.rollout import EnvRunner, collect_rollout

    envs = make_vec_env("frozenlake", config.num_envs, image_size=8)
    runner = EnvRunner(envs, [config.seed + i for i in range(config.num_envs)])
    rollout = collect_rollout(RandomAgent(action_names("frozenlake")), runner, config.num_steps)
    envs.close()
    return rollout.actions.numel()


def test_configs_are_frozen_and_validated():
    c = preset("default", "cnn")
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.lr = 1.0
    with pytest.raises(VlmAgentError, match="lr must be positive"):
        dataclasses.replace(c, lr=0.0)
    with pytest.raises(VlmAgentError, match="gamma"):
        dataclasses.replace(c, gamma=1.5)
    with pytest.raises(VlmAgentError, match="eval_episodes"):
        dataclasses.replace(c, eval_every=100, eval_episodes=0)


def test_dict_round_trip_and_unknown_keys():
    c = dataclasses.replace(preset("paper", "vlm"), seed=9, target_kl=0.02)
    assert PPOConfig.from_dict(c.to_dict()) == c
    with pytest.raises(VlmAgentError, match="unknown PPO config keys: bogus"):
        PPOConfig.from_dict({**c.to_dict(), "bogus": 1})
