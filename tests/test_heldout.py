"""The final-vs-start comparison: the VLM's starting policy is its zero-shot policy, the
baseline evaluation is cached, and the comparison is paired on the same episodes."""

import json

import numpy as np
import pytest
import torch

from vlmagent.agents import make_agent
from vlmagent.envs import make_vec_env
from vlmagent.evaluate import evaluate
from vlmagent.heldout import baseline_key, final_vs_start
from vlmagent.seeding import seed_everything

ENV = "MiniGrid-Empty-5x5-v0"
OPTIONS = {"image_size": 32}


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("VLMAGENT_CACHE_DIR", str(tmp_path / "cache"))


@pytest.fixture(autouse=True, scope="module")
def _one_thread_here(one_torch_thread):
    """One torch thread for this module."""


def vlm(model_dir, **kw):
    seed_everything(0)
    return make_agent("vlm", env=ENV, env_options=OPTIONS, model=str(model_dir), lora_r=4, **kw)


def perturb_lora(agent, scale=0.5):
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in agent.trainable_groups()["policy"]:
            p.add_(scale * torch.randn(p.shape, generator=gen))


def observations():
    envs = make_vec_env(ENV, 2, **OPTIONS)
    obs, _ = envs.reset(seed=[3, 4])
    return obs


def test_starting_policy_is_the_zero_shot_policy(tiny_idefics_dir):
    fresh = vlm(tiny_idefics_dir)
    trained = vlm(tiny_idefics_dir)
    perturb_lora(trained)
    obs = observations()
    zero_shot = fresh.action_probs(obs)
    assert not torch.allclose(trained.action_probs(obs), zero_shot, atol=1e-4)
    with trained.starting_policy():
        assert torch.equal(trained.action_probs(obs), zero_shot)
    assert not torch.allclose(trained.action_probs(obs), zero_shot, atol=1e-4)  # restored


@pytest.mark.slow
def test_final_vs_start_pairs_the_same_episodes_and_caches_the_baseline(tiny_idefics_dir,
                                                                          tmp_path):
    agent = vlm(tiny_idefics_dir)
    perturb_lora(agent, 2.0)
    held = final_vs_start(agent, ENV, episodes=4, seed=3, env_options=OPTIONS)
    assert not held.cached and held.baseline_label == "zero-shot"
    assert held.final.seeds == held.baseline.seeds
    zero_shot = evaluate(vlm(tiny_idefics_dir), ENV, episodes=4, seed=3, env_options=OPTIONS)
    assert held.baseline.returns == zero_shot.returns
    diffs = np.array(held.final.returns) - np.array(held.baseline.returns)
    assert held.diff.mean_diff == pytest.approx(diffs.mean())
    assert held.line.startswith(f"final policy {held.final.mean_return:.2f} vs zero-shot ")
    assert held.line.endswith(f"on 4 held-out episodes ({diffs.mean():+.2f})")

    # The baseline does not depend on the adapters: another agent of the same model, with
    # other adapter weights and another LoRA rank in its config, reuses it from the cache.
    other = vlm(tiny_idefics_dir)
    other.cfg.lora_r = 8
    again = final_vs_start(other, ENV, episodes=4, seed=3, env_options=OPTIONS)
    assert again.cached and again.baseline.returns == held.baseline.returns
    # A damaged cache entry is recomputed, not trusted.
    key = baseline_key(agent, ENV, OPTIONS, 4, 3, False)
    (tmp_path / "cache" / "baselines" / f"{key}.json").write_text("{not json")
    third = final_vs_start(agent, ENV, episodes=4, seed=3, env_options=OPTIONS)
    assert not third.cached and third.baseline.returns == held.baseline.returns
    json.dumps(held.to_dict())


def test_the_key_changes_with_what_changes_the_starting_policy(tiny_idefics_dir):
    agent = vlm(tiny_idefics_dir)
    key = baseline_key(agent, ENV, OPTIONS, 4, 3, False)
    assert baseline_key(agent, ENV, OPTIONS, 5, 3, False) != key
    assert baseline_key(agent, ENV, OPTIONS, 4, 4, False) != key
    assert baseline_key(agent, ENV, {"image_size": 48}, 4, 3, False) != key
    norm = vlm(tiny_idefics_dir, action_norm="token")
    assert baseline_key(norm, ENV, OPTIONS, 4, 3, False) != key


def test_an_agent_without_a_starting_policy_is_compared_with_random():
    seed_everything(0)
    cnn = make_agent("cnn", env=ENV, env_options=OPTIONS, image_size=40)
    held = final_vs_start(cnn, ENV, episodes=3, seed=1, env_options=OPTIONS)
    assert held.baseline_label == "random"
    assert held.final.seeds == held.baseline.seeds
