"""``critic="adapter"``: the critic's own LoRA adapters, a second forward of the same rows.

What must hold: the critic's value is a forward through its adapters alone (equal to the
per-prompt reference forward, with and without the frozen lower layers kept); the value
loss never reaches the policy's adapters and the policy loss never the critic's; the
policy's scores do not depend on the critic; saved, loaded and shipped with a model, it
comes back exactly.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from vlmagent.agents.heads import VALUE_HEAD_FILE
from vlmagent.agents.vlm import VLMAgent, VLMConfig
from vlmagent.errors import VlmAgentError
from vlmagent.models.lora import CRITIC, lora_parameters
from vlmagent.testing.tiny import TINY_FAMILIES

ACTIONS = ["move forward", "pick up", "move left", "move right"]
TEXTS = (
    "My mission is: get a yellow key.\nI see:\n- a red key 1 step ahead of me",
    "I see:\n- a wall 1 step to my north\n- a trap 1 step to my east",
)


def obs() -> dict:
    img = np.random.RandomState(0).randint(0, 256, (len(TEXTS), 48, 48, 3), dtype=np.uint8)
    return {"image": img, "text": TEXTS}


def agent(model_dir, **kw) -> VLMAgent:
    return VLMAgent.from_config(VLMConfig(model=str(model_dir), lora_r=4, critic="adapter",
                                          **kw), ACTIONS)


def perturb(params, seed: int) -> None:
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for p in params:
            p.normal_(0, 0.1)


@pytest.mark.parametrize("family", list(TINY_FAMILIES))
def test_the_critic_reads_its_own_adapters_only(tiny_model_dir, family) -> None:
    """The fast path (packed rows, the lower layers' output reused from the policy's
    forward) against the reference (scoring "full": one forward per prompt, every layer),
    both with the same non-zero adapters; moving the policy's adapters leaves the value,
    moving the critic's leaves the scores."""
    fast = agent(tiny_model_dir(family), lora_layers=1)
    ref = agent(tiny_model_dir(family), lora_layers=1, scoring="full")
    for a in (fast, ref):
        perturb(lora_parameters(a.peft_model, "default"), 1)
        perturb(lora_parameters(a.peft_model, CRITIC), 2)
        a.value_head.load_state_dict(fast.value_head.state_dict())
    with torch.no_grad():
        logits, value = fast.policy(obs())
        logits_ref, value_ref = ref.policy(obs())
        torch.testing.assert_close(value, value_ref, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(logits, logits_ref, atol=1e-4, rtol=1e-5)
        again = fast.policy(obs())  # the second time from the kept lower layers
        torch.testing.assert_close(again[1], value, atol=1e-6, rtol=1e-6)
        perturb(lora_parameters(fast.peft_model, "default"), 3)
        moved_policy = fast.policy(obs())
        assert not torch.allclose(moved_policy[0], logits)
        torch.testing.assert_close(moved_policy[1], value, atol=1e-6, rtol=1e-6)
        perturb(lora_parameters(fast.peft_model, CRITIC), 4)
        moved_critic = fast.policy(obs())
        torch.testing.assert_close(moved_critic[0], moved_policy[0], atol=1e-6, rtol=1e-6)
        assert not torch.allclose(moved_critic[1], value)


def test_a_fresh_critic_starts_as_the_shared_one(tiny_idefics_dir) -> None:
    """Its adapters start at zero, so before any training it reads what the shared
    critic reads (same value head seed): the same values."""
    sep = agent(tiny_idefics_dir)
    shared = VLMAgent.from_config(VLMConfig(model=str(tiny_idefics_dir), lora_r=4), ACTIONS)
    with torch.no_grad():
        torch.testing.assert_close(sep.policy(obs())[1], shared.policy(obs())[1],
                                   atol=1e-6, rtol=1e-6)


def test_each_loss_trains_its_own_adapters(tiny_idefics_dir) -> None:
    a = agent(tiny_idefics_dir, lora_layers=2)
    perturb(lora_parameters(a.peft_model), 5)  # non-zero B: every LoRA tensor gets a grad
    groups = a.trainable_groups()
    critic = lora_parameters(a.peft_model, CRITIC)
    assert {id(p) for p in critic} <= {id(p) for p in groups["value"]}
    assert not {id(p) for p in critic} & {id(p) for p in groups["policy"]}
    assert all(p.requires_grad for p in lora_parameters(a.peft_model))
    for which in ("value", "policy"):
        a.peft_model.zero_grad(set_to_none=True)
        logits, value = a.policy(obs())
        (value.sum() if which == "value" else logits.log_softmax(-1)[:, 0].sum()).backward()
        touched = {n for n, p in a.peft_model.named_parameters()
                   if p.grad is not None and p.grad.abs().sum() > 0}
        assert touched, which
        mine = f".{CRITIC}." if which == "value" else ".default."
        assert all(mine in n for n in touched), (which, sorted(touched)[:3])
    # peft's set_adapter froze the inactive adapter; the switch back restored it.
    assert all(p.requires_grad for p in lora_parameters(a.peft_model))


def test_saved_loaded_and_shipped_it_comes_back(tiny_idefics_dir, tmp_path) -> None:
    a = agent(tiny_idefics_dir, lora_layers=1)
    perturb(lora_parameters(a.peft_model), 6)
    perturb(a.value_head.parameters(), 7)
    with torch.no_grad():
        want = a.policy(obs())
    a.save_weights(tmp_path / "ckpt")
    for name in ("adapter_model.safetensors", VALUE_HEAD_FILE):
        assert (tmp_path / "ckpt" / CRITIC / name).is_file(), name
    assert not (tmp_path / "ckpt" / VALUE_HEAD_FILE).exists()
    b = agent(tiny_idefics_dir, lora_layers=1)
    b.load_weights(tmp_path / "ckpt")
    with torch.no_grad():
        got = b.policy(obs())
    torch.testing.assert_close(got[0], want[0], atol=0, rtol=0)
    torch.testing.assert_close(got[1], want[1], atol=0, rtol=0)
    # A model folder with the checkpoint's critic/ starts there: the same values, a fresh
    # (zero) policy adapter.
    model = tmp_path / "model"
    shutil.copytree(tiny_idefics_dir, model)
    shutil.copytree(tmp_path / "ckpt" / CRITIC, model / CRITIC)
    c = agent(model, lora_layers=1)
    assert c.value_head_source == str(model / CRITIC)
    with torch.no_grad():
        torch.testing.assert_close(c.policy(obs())[1], want[1], atol=1e-6, rtol=1e-6)
    assert all(float(p.detach().abs().sum()) == 0 for n, p in c.peft_model.named_parameters()
               if ".default." in n and "lora_B" in n)
    # The shipped critic keeps its own modules (the top layer) under a policy on two.
    d = agent(model, lora_layers=2)
    with torch.no_grad():
        torch.testing.assert_close(d.policy(obs())[1], want[1], atol=1e-6, rtol=1e-6)
    off = agent(model, lora_layers=1, pretrained_value_head=False)
    assert off.value_head_source is None
    (model / CRITIC / "adapter_model.safetensors").write_bytes(b"")
    with pytest.raises(VlmAgentError, match="not a readable adapter file"):
        agent(model, lora_layers=1)


def test_a_bad_critic_is_a_one_line_error() -> None:
    with pytest.raises(VlmAgentError, match="unknown critic 'separate'; choose shared, adapter"):
        VLMConfig(critic="separate")


def test_the_critic_alone_gives_the_policys_values(tiny_idefics_dir) -> None:
    """critic_values (no policy forward) is the value policy() returns."""
    a = agent(tiny_idefics_dir, lora_layers=1)
    perturb(lora_parameters(a.peft_model), 8)
    with torch.no_grad():
        torch.testing.assert_close(a.critic_values(obs()), a.policy(obs())[1],
                                   atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(a.value(obs()), a.policy(obs())[1].detach(), atol=1e-6,
                               rtol=1e-6)
    shared = VLMAgent.from_config(VLMConfig(model=str(tiny_idefics_dir), lora_r=4), ACTIONS)
    with pytest.raises(VlmAgentError, match="critic adapter"):
        shared.critic_values(obs())


@pytest.mark.slow
def test_pretraining_ships_a_critic_that_learned(tiny_idefics_dir, tmp_path) -> None:
    """``critic_steps``: after the model, a critic trained on the corpus's value targets is
    written to critic/, pretrain.json records it, its fit improved, and an agent with
    ``critic adapter`` starts from it."""
    import json

    from vlmagent.pretrain.train import PretrainConfig, pretrain

    out = tmp_path / "model"
    cfg = PretrainConfig(samples=64, steps=2, batch_size=8, hidden=64, layers=2,
                         intermediate=128, vocab_size=600, log_every=1, critic_steps=40,
                         critic_options={"samples": 300, "batch_size": 16, "lr": 3e-3,
                                         "layers": 1, "lora_r": 4, "log_every": 20})
    pretrain(cfg, out, log=lambda s: None)
    record = json.loads((out / "pretrain.json").read_text())["critic"]
    assert record["config"]["steps"] == 40 and record["config"]["seed"] == cfg.seed
    assert record["states"] > 100 and record["held_out_states"] > 10
    first, last = (h["mse"] for h in (record["history"][0], record["history"][-1]))
    assert last < first, record["history"]
    assert np.isfinite(record["held_out_r2"])
    for name in ("adapter_config.json", "adapter_model.safetensors", VALUE_HEAD_FILE):
        assert (out / CRITIC / name).is_file(), name
    a = VLMAgent.from_config(VLMConfig(model=str(out), critic="adapter", lora_r=4,
                                       lora_layers=2), ACTIONS)
    assert a.value_head_source == str(out / CRITIC)
    assert any(float(p.detach().abs().sum()) > 0 for p in lora_parameters(a.peft_model, CRITIC))


def test_a_critics_training_does_not_depend_on_what_ran_before(tiny_idefics_dir,
                                                               tmp_path) -> None:
    """The same CriticConfig on the same model trains the same critic, bit for bit, whatever
    the process's random state was (a one-command pretraining and one resumed from a folder
    reach it after different work)."""
    from safetensors.torch import load_file

    from vlmagent.pretrain.corpus import CorpusConfig
    from vlmagent.pretrain.critic import CriticConfig, pretrain_critic

    cfg = CriticConfig(samples=120, steps=6, batch_size=8, layers=1, lora_r=4, log_every=3)
    weights = []
    for i, before in enumerate((1, 2)):
        model = tmp_path / f"m{i}"
        shutil.copytree(tiny_idefics_dir, model)
        torch.manual_seed(before)
        torch.rand(before * 7)  # a different random state at the call
        pretrain_critic(model, cfg, CorpusConfig(), render_size=32, log=lambda s: None)
        weights.append({**load_file(str(model / CRITIC / "adapter_model.safetensors")),
                        **load_file(str(model / CRITIC / VALUE_HEAD_FILE))})
    assert weights[0].keys() == weights[1].keys() and weights[0]
    for name, w in weights[0].items():
        assert torch.equal(w, weights[1][name]), name


@pytest.mark.parametrize("opts,said", [
    ('{"bogus": 1}', "--critic-options: unknown fields ['bogus']"),
    ('{"steps": 5}', "critic_options: unknown fields ['steps']")])
def test_a_bad_critic_option_is_one_line(tmp_path, opts, said) -> None:
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "scripts" / "pretrain_tiny.py"
    res = subprocess.run([sys.executable, str(script), "--out", str(tmp_path / "m"),
                          "--critic-steps", "10", "--critic-options", opts],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and said in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "m").exists()
