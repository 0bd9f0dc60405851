"""The VLM agent: policy = softmax of Eq. 1 scores, value head, LoRA training, save/load."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vlmagent.agents.heads import VALUE_HEAD_FILE
from vlmagent.agents.vlm import VLMAgent, VLMConfig
from vlmagent.errors import VlmAgentError
from vlmagent.scoring import ActionScorer

ACTIONS = ["move forward", "pick up", "move left", "move right", "move back"]
TEXTS = (
    "Possible game actions are: move forward, pick up, move left, move right, move back.\n"
    "My mission is: get a yellow key.\nI see:\n- a red key 1 step ahead of me\n"
    "I am carrying nothing.",
    "I took action noop.\nI see:\n- a wall 1 step to my north\n- a trap 1 step to my east",
    "I see:\n- the goal 14 steps to my south-east",
)


def obs(seed: int = 0) -> dict:
    img = np.random.RandomState(seed).randint(0, 256, (len(TEXTS), 48, 48, 3), dtype=np.uint8)
    return {"image": img, "text": TEXTS}


def agent(model_dir, **kw) -> VLMAgent:
    return VLMAgent.from_config(VLMConfig(model=str(model_dir), **kw), ACTIONS)


def test_policy_is_the_softmax_of_the_action_log_likelihoods(tiny_idefics_dir):
    ag = agent(tiny_idefics_dir)
    o = obs()
    ll = ag.action_log_likelihoods(o)
    assert ll.shape == (3, 5)
    probs = ag.action_probs(o)
    torch.testing.assert_close(probs, torch.softmax(ll.float(), -1))
    actions, logprobs, values = ag.act(o, greedy=True)
    assert torch.equal(actions, ll.argmax(-1))
    torch.testing.assert_close(logprobs, probs.log()[torch.arange(3), actions])
    assert values.shape == (3,) and values.dtype == torch.float32
    lp, ent, v = ag.evaluate_actions(o, actions)
    torch.testing.assert_close(lp, logprobs)
    torch.testing.assert_close(v, values)
    assert (ent > 0).all() and (ent <= np.log(5) + 1e-6).all()


def test_action_prompts_and_ablations(tiny_idefics_dir):
    ag = agent(tiny_idefics_dir)
    prompts = ag.action_prompts(TEXTS[1])
    assert len(prompts) == 5
    for p, a in zip(prompts, ACTIONS, strict=True):
        assert p.endswith("the next best action would be to " + a)
        assert TEXTS[1] in p and "<image>" in p and p.startswith("<s>User:")
    no_text = agent(tiny_idefics_dir, use_text=False).action_prompts(TEXTS[1])[0]
    assert TEXTS[1] not in no_text and "minigrid world. Avoid the traps!" in no_text
    no_image = agent(tiny_idefics_dir, use_image=False).action_prompts(TEXTS[1])[0]
    assert "<image>" not in no_image and TEXTS[1] in no_image
    custom = agent(tiny_idefics_dir, state_template="State: {}",
                   action_template="I {}.").action_prompts("x")
    assert custom[0].endswith("State: x<end_of_utterance>\nAssistant: I move forward.")


@pytest.mark.slow
def test_one_backward_trains_lora_and_value_head_only(tiny_idefics_dir):
    ag = agent(tiny_idefics_dir)
    groups = ag.trainable_groups()
    assert groups["policy"] and groups["value"]
    base = {n: p.detach().clone() for n, p in ag.peft_model.named_parameters()
            if "lora_" not in n}
    adapters = [p.detach().clone() for p in groups["policy"]]
    o = obs()
    before = ag.action_log_likelihoods(o).detach()
    opt = torch.optim.Adam(groups["policy"] + groups["value"], lr=1e-2)
    logprob, _, value = ag.evaluate_actions(o, torch.tensor([0, 1, 2]))
    (-logprob.sum() + (value - 1.0).pow(2).sum()).backward()
    lora_b = [p for n, p in ag.peft_model.named_parameters() if "lora_B" in n]
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in lora_b)
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in groups["value"])
    opt.step()
    for n, p in ag.peft_model.named_parameters():
        if "lora_" not in n:
            assert not p.requires_grad and p.grad is None and torch.equal(p, base[n]), n
    assert any(not torch.equal(a, p) for a, p in zip(adapters, groups["policy"], strict=True))
    assert (ag.action_log_likelihoods(o) - before).abs().max() > 1e-4


def _perturb(ag: VLMAgent, seed: int = 1) -> None:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in ag.trainable_groups()["policy"] + ag.trainable_groups()["value"]:
            p.add_(torch.randn(p.shape, generator=gen) * 0.05)


@pytest.mark.slow
def test_save_load_roundtrip_and_peft_compatibility(tiny_idefics_dir, tmp_path):
    from peft import PeftModel

    from vlmagent.models.loading import load_model

    ag = agent(tiny_idefics_dir)
    _perturb(ag)
    o = obs()
    with torch.no_grad():
        want_ll, want_v = ag.policy(o)
    ag.save_weights(tmp_path)
    for f in ("adapter_config.json", "adapter_model.safetensors", VALUE_HEAD_FILE):
        assert (tmp_path / f).is_file(), f

    fresh = VLMAgent.from_description(json.loads(json.dumps(ag.describe())))
    with torch.no_grad():
        assert (fresh.policy(o)[0] - want_ll).abs().max() > 1e-4  # untrained adapters differ
    fresh.load_weights(tmp_path)
    with torch.no_grad():
        got_ll, got_v = fresh.policy(o)
    torch.testing.assert_close(got_ll, want_ll, atol=0, rtol=0)
    torch.testing.assert_close(got_v, want_v, atol=0, rtol=0)

    # The adapter directory is plain peft: PeftModel.from_pretrained on the base model.
    lm = load_model(str(tiny_idefics_dir))
    peft_model = PeftModel.from_pretrained(lm.model, str(tmp_path))
    s = ActionScorer(peft_model, lm.processor, lm.family, ag.prompts)
    with torch.no_grad():
        ll = s.score(o["image"], o["text"], ACTIONS).log_likelihoods
    torch.testing.assert_close(ll.float(), want_ll.float(), atol=1e-6, rtol=0)

    with pytest.raises(VlmAgentError, match="no LoRA adapter"):
        fresh.load_weights(tmp_path / "missing")


def test_describe_has_everything_to_rebuild(tiny_idefics_dir):
    ag = agent(tiny_idefics_dir, scoring="full", action_norm="token", lora_r=8,
               lora_targets="language", use_text=False, action_template="I {}.")
    d = ag.describe()
    assert d["kind"] == "vlm" and d["action_names"] == ACTIONS and d["family"] == "idefics"
    for key, value in dict(scoring="full", action_norm="token", lora_r=8, lora_alpha=16,
                           lora_dropout=0.0, lora_targets="language", use_image=True,
                           use_text=False, action_template="I {}.").items():
        assert d["config"][key] == value, key
    # Each setting once: under "config", not repeated at the top level (issue 12).
    assert not set(d) & set(d["config"]) - {"model"}
    rebuilt = VLMAgent.from_description(d)
    assert rebuilt.describe() == d
    with torch.no_grad():
        torch.testing.assert_close(rebuilt.action_log_likelihoods(obs()),
                                   ag.action_log_likelihoods(obs()))


def test_base_model_stays_in_eval_mode(tiny_idefics_dir):
    ag = agent(tiny_idefics_dir)
    ag.train()
    assert ag.training and ag.value_head.training
    assert not any(m.training for m in ag.peft_model.modules())


def test_text_only_model_gets_the_description_only(tiny_model_dir):
    ag = agent(tiny_model_dir("llama"))
    assert all("<image>" not in p for p in ag.action_prompts(TEXTS[0]))
    actions, logprobs, values = ag.act({"text": TEXTS})  # no image needed
    assert actions.shape == logprobs.shape == values.shape == (3,)


def test_bad_config_values_are_user_errors(tiny_idefics_dir):
    with pytest.raises(VlmAgentError, match="scoring"):
        agent(tiny_idefics_dir, scoring="fastest")
    with pytest.raises(VlmAgentError, match="placeholder"):
        agent(tiny_idefics_dir, state_template="no slot")
    with pytest.raises(VlmAgentError, match="lora-r"):
        agent(tiny_idefics_dir, lora_r=0)


@pytest.mark.slow
def test_4bit_on_cpu_keeps_lora_gradients_after_a_no_grad_rollout(tiny_idefics_dir):
    pytest.importorskip("bitsandbytes")
    ag = agent(tiny_idefics_dir, quantize="4bit", device="cpu")
    assert any(type(m).__name__ == "Linear4bit" for m in ag.peft_model.modules())
    o = obs()
    ag.act(o)  # eval-mode no-grad forward: the trap that silently zeroes LoRA gradients
    _perturb(ag)  # non-zero B, so every adapter matrix gets a gradient
    ag.act(o)
    logprob, _, _ = ag.evaluate_actions(o, torch.tensor([0, 1, 2]))
    logprob.sum().backward()
    grads = [p.grad for p in ag.trainable_groups()["policy"]]
    assert all(g is not None and g.abs().sum() > 0 for g in grads)


def test_encoding_cache_changes_nothing_and_stays_bounded(tiny_idefics_dir):
    ag = agent(tiny_idefics_dir, lora_r=4)
    o = obs()
    direct = ag.scorer.score(o["image"], list(o["text"]), ACTIONS).log_likelihoods
    cached_first = ag.action_log_likelihoods(o)
    # Reordered, repeated and new states: cache hits and misses mixed in one batch.
    mixed = {"image": np.concatenate([o["image"][::-1], obs(seed=7)["image"][:1]]),
             "text": (*o["text"][::-1], o["text"][0])}
    cached_mixed = ag.action_log_likelihoods(mixed)
    direct_mixed = ag.scorer.score(mixed["image"], list(mixed["text"]), ACTIONS).log_likelihoods
    assert torch.equal(cached_first, direct)
    assert torch.equal(cached_mixed, direct_mixed)
    # The same text with another image is another state (index 2 holds text 0, image 0).
    assert not torch.equal(cached_mixed[2], cached_mixed[3])
    ag.encode_cache_size = 2
    ag.action_log_likelihoods(o)
    assert len(ag._encodings) == 2


def test_a_value_head_shipped_with_the_model_is_where_training_starts(tiny_idefics_dir, tmp_path):
    import shutil

    from safetensors.torch import save_file

    from vlmagent.agents.heads import ValueHead

    model = tmp_path / "model"
    shutil.copytree(tiny_idefics_dir, model)
    plain = agent(model)
    assert plain.value_head_source is None
    torch.manual_seed(123)
    shipped = ValueHead(plain.scorer.value_size)
    save_file({k: v.contiguous() for k, v in shipped.state_dict().items()},
              str(model / VALUE_HEAD_FILE))
    loaded = agent(model)
    assert loaded.value_head_source == str(model / VALUE_HEAD_FILE)
    with torch.no_grad():
        h = torch.randn(3, plain.scorer.value_size)
        assert torch.equal(loaded.value_head(h), shipped(h))
        assert not torch.equal(plain.value_head(h), shipped(h))
    # Off, or for another value input, the head starts fresh.
    assert agent(model, pretrained_value_head=False).value_head_source is None
    assert agent(model, value_input="mean").value_head_source is None
    # A head of another width is a one-line error, not a silent fresh start.
    save_file({k: v.contiguous() for k, v in ValueHead(8).state_dict().items()},
              str(model / VALUE_HEAD_FILE))
    with pytest.raises(VlmAgentError, match="does not fit this model's value head"):
        agent(model)
