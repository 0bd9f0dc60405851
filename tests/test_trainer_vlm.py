"""The PPO loop with a tiny local VLM (Idefics v1, random weights): an update moves the
LoRA adapters and the value head only; the checkpoint is a peft adapter directory that
rebuilds an agent with identical action probabilities; resume after Ctrl-C is exact."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from vlmagent.agents import make_agent
from vlmagent.checkpoint import load_checkpoint, rebuild_agent
from vlmagent.envs import make_vec_env
from vlmagent.ppo.config import preset
from vlmagent.ppo.trainer import TIMING_KEYS, resume, train
from vlmagent.seeding import seed_everything

ENV = "MiniGrid-Empty-5x5-v0"
OPTIONS = {"image_size": 32}


@pytest.fixture(autouse=True, scope="module")
def _one_thread_here(one_torch_thread):
    """Every test and module fixture of this file runs on one torch thread."""


@pytest.fixture(scope="module")
def tiny_idefics(tmp_path_factory):
    from vlmagent.testing.tiny import build_tiny_model

    return build_tiny_model("idefics", tmp_path_factory.mktemp("tiny") / "idefics")


def vlm_agent(model_dir):
    seed_everything(0)
    return make_agent("vlm", env=ENV, env_options=OPTIONS, model=str(model_dir), lora_r=4)


def config(**kw):
    base = replace(preset("default", "vlm"), num_envs=2, num_steps=4, total_steps=8,
                   num_minibatches=2, grad_accum=2, lr=1e-2, value_lr=1e-2, seed=5)
    return replace(base, **kw)


def observations():
    envs = make_vec_env(ENV, 2, **OPTIONS)
    obs, _ = envs.reset(seed=[40, 41])
    return obs


def metric_lines(run):
    return [{k: v for k, v in json.loads(x).items() if k not in TIMING_KEYS}
            for x in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_update_moves_lora_and_value_head_only_and_checkpoint_round_trips(tiny_idefics, tmp_path):
    agent = vlm_agent(tiny_idefics)
    groups = agent.trainable_groups()
    trained_ids = {id(p) for ps in groups.values() for p in ps}
    before = {n: p.detach().clone() for n, p in agent.named_parameters()}
    obs = observations()
    probs_before = agent.action_probs(obs)
    base_names = [n for n, p in agent.named_parameters() if id(p) not in trained_ids]
    assert base_names and groups["policy"] and groups["value"]

    result = train(agent, ENV, config(), tmp_path / "run", env_options=OPTIONS)
    assert result.status == "completed"
    after = dict(agent.named_parameters())
    assert all(torch.equal(before[n], after[n]) for n in base_names)
    lora = {id(p) for p in groups["policy"]}
    value = {id(p) for p in groups["value"]}
    changed = {id(p) for n, p in after.items() if not torch.equal(before[n], p)}
    assert changed & lora and changed & value and changed <= lora | value

    final = tmp_path / "run" / "final"
    assert {"adapter_config.json", "adapter_model.safetensors", "value_head.safetensors",
            "vlmagent.json", "trainer_state.pt"} <= {p.name for p in final.iterdir()}
    info = load_checkpoint(final).info
    assert info["env"] == ENV and info["agent"]["model"] == str(tiny_idefics)
    rebuilt = rebuild_agent(final)
    assert torch.equal(rebuilt.action_probs(obs), agent.action_probs(obs))
    assert not torch.equal(probs_before, agent.action_probs(obs))


@pytest.mark.slow
def test_vlm_resume_after_ctrl_c_is_exact(tiny_idefics, tmp_path):
    cfg = config(num_steps=2, total_steps=8, num_minibatches=1)
    train(vlm_agent(tiny_idefics), ENV, cfg, tmp_path / "ref", env_options=OPTIONS)

    def stop(metrics):
        if metrics["update"] == 1:
            raise KeyboardInterrupt

    stopped = train(vlm_agent(tiny_idefics), ENV, cfg, tmp_path / "run", env_options=OPTIONS,
                    on_update=stop)
    assert stopped.interrupted and stopped.global_step == 4
    resume(tmp_path / "run")
    assert metric_lines(tmp_path / "run") == metric_lines(tmp_path / "ref")
    assert len(metric_lines(tmp_path / "ref")) == 2
    obs = observations()
    a = rebuild_agent(tmp_path / "ref" / "final").action_probs(obs)
    b = rebuild_agent(tmp_path / "run" / "final").action_probs(obs)
    assert torch.equal(a, b)
    assert np.isfinite(metric_lines(tmp_path / "run")[-1]["value_loss"])


def test_a_run_rebuilt_from_its_description_starts_from_its_first_weights(tiny_idefics):
    """``train --resume`` of a run stopped before its first checkpoint rebuilds the agent
    from config.json's description with the run's seed (vlmagent.agents.build_agent): the
    same LoRA adapters and heads as the run as first started, whatever ran before."""
    from vlmagent.agents import build_agent

    fresh = build_agent("vlm", ENV, OPTIONS, {"model": str(tiny_idefics), "lora_r": 4}, 7)
    torch.manual_seed(123)
    again = build_agent(json.loads(json.dumps(fresh.describe())), ENV, OPTIONS, seed=7)
    named = dict(again.named_parameters())
    assert named.keys() == dict(fresh.named_parameters()).keys()
    for name, p in fresh.named_parameters():
        assert torch.equal(p, named[name]), name
