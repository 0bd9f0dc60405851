"""PPO config presets and validation."""

import dataclasses

import pytest

from vlmagent.errors import VlmAgentError
from vlmagent.ppo.config import (
    AdvantageSettings,
    CheckpointSettings,
    EvalSettings,
    LossSettings,
    OptimizerSettings,
    PPOConfig,
    RolloutSettings,
    preset,
    preset_agent_options,
    preset_names,
)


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


def test_unknown_agent_kind_is_a_one_line_error():
    for call in (lambda: preset("default", "alien"), lambda: preset_names("alien"),
                 lambda: preset_agent_options("default", "alien")):
        with pytest.raises(VlmAgentError, match="no PPO presets for agent kind 'alien'") as err:
            call()
        assert "\n" not in str(err.value)
        assert "vlm, cnn, random" in str(err.value)
    # "random" shares the CNN's loop settings on purpose; the CNN has no agent presets.
    assert preset_names("random") == preset_names("cnn") == ["default", "paper"]
    assert preset_agent_options("default", "cnn") == {}
    assert preset_agent_options("default", "vlm") == {
        "detach_value": True, "lora_layers": 2, "policy_head": True, "prior_cutoff": 24.0}
    with pytest.raises(VlmAgentError, match="unknown preset 'huge' for agent 'vlm'"):
        preset_agent_options("huge", "vlm")


#: The flat keys of every run's config.json "ppo" (old run folders must keep loading).
FLAT_KEYS = {
    "total_steps", "num_envs", "num_steps", "seed", "invalid_penalty",
    "gamma", "gae_lambda", "advantage", "group_size", "step_weight", "group_scale",
    "episode_mean", "drop_zero_groups", "bootstrap_truncation",
    "clip_coef", "clip_vloss", "ent_coef", "vf_coef", "kl_coef", "max_kl", "norm_adv",
    "norm_adv_scope",
    "update_epochs", "num_minibatches", "grad_accum", "max_grad_norm", "clip_per_group",
    "target_kl", "lr", "value_lr", "head_lr", "adam_eps", "anneal_lr",
    "eval_every", "eval_episodes", "probe_states", "eval_seed", "eval_greedy",
    "final_eval_episodes",
    "checkpoint_every",
}
SECTIONS = (RolloutSettings, AdvantageSettings, LossSettings, OptimizerSettings, EvalSettings,
            CheckpointSettings)


def test_the_config_is_its_sections_flat():
    names = [f.name for f in dataclasses.fields(PPOConfig)]
    assert names == [f.name for s in SECTIONS for f in dataclasses.fields(s)]
    assert set(names) == FLAT_KEYS and set(PPOConfig().to_dict()) == FLAT_KEYS
    c = PPOConfig(**{**PPOConfig().to_dict(), "lr": 3e-3, "eval_every": 64})
    assert (c.lr, c.eval_every, c.batch_size, c.estimator.name) == (3e-3, 64, 8 * 128, "gae")
    assert isinstance(c, OptimizerSettings) and isinstance(c, EvalSettings)
    with pytest.raises(TypeError):
        PPOConfig(100)  # keyword-only: the field order is not an interface


@pytest.mark.parametrize(("cls", "kw", "message"), [
    (RolloutSettings, {"num_envs": 0}, "num_envs must be at least 1"),
    (RolloutSettings, {"seed": -1}, "seed must not be negative"),
    (AdvantageSettings, {"gae_lambda": 1.5}, "gamma and gae_lambda"),
    (AdvantageSettings, {"advantage": "ppo"}, "unknown advantage estimator"),
    (AdvantageSettings, {"advantage": "grpo", "group_size": 1}, "at least 2"),
    (AdvantageSettings, {"step_weight": -1.0}, "step_weight must not be negative"),
    (LossSettings, {"clip_coef": 0.0}, "clip_coef must be positive"),
    (LossSettings, {"norm_adv_scope": "epoch"}, "norm_adv_scope"),
    (LossSettings, {"max_kl": 0.0}, "max_kl must be positive"),
    (LossSettings, {"vf_coef": -0.5}, "vf_coef must not be negative"),
    (OptimizerSettings, {"grad_accum": 0}, "grad_accum must be at least 1"),
    (OptimizerSettings, {"value_lr": float("inf")}, "value_lr must be a finite number"),
    (OptimizerSettings, {"max_grad_norm": -1.0}, "max_grad_norm must be positive"),
    (EvalSettings, {"eval_every": 10, "eval_episodes": 0}, "eval_episodes must be at least 1"),
    (EvalSettings, {"final_eval_episodes": -1}, "final_eval_episodes must not be negative"),
    (CheckpointSettings, {"checkpoint_every": -1}, "checkpoint_every must not be negative"),
])
def test_each_section_checks_its_own_fields(cls, kw, message):
    cls()  # the defaults are valid on their own
    with pytest.raises(VlmAgentError, match=message):
        cls(**kw)
    with pytest.raises(VlmAgentError, match=message):
        PPOConfig(**kw)  # and the same check runs in the composed config


def test_checks_across_sections_stay_in_the_config():
    RolloutSettings(num_envs=6)
    AdvantageSettings(advantage="grpo", group_size=4)  # fine apart ...
    with pytest.raises(VlmAgentError, match="--group-size 4 must divide --num-envs 6"):
        PPOConfig(num_envs=6, advantage="grpo", group_size=4)  # ... not together
    OptimizerSettings(num_minibatches=512)
    with pytest.raises(VlmAgentError, match="leave fewer than 2 samples each"):
        PPOConfig(num_envs=2, num_steps=16, num_minibatches=512)
