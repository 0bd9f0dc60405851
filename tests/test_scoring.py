"""Eq. 1 scoring: shared-prefix path == full path == a plain teacher-forced computation.

All in fp32 on tiny random models of every family, with two states of very different
prompt lengths in one batch (padding) and actions of 1 to 9 tokens.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlmagent.errors import VlmAgentError
from vlmagent.models.loading import load_model
from vlmagent.models.lora import apply_lora, lora_parameters
from vlmagent.prompts import PromptBuilder
from vlmagent.scoring import ActionScorer

FAMILIES = ["idefics", "idefics2", "idefics3", "smolvlm", "llava", "llama",
            "qwen2_vl", "qwen2_5_vl", "qwen3_vl", "gemma3"]
TEXTS = [
    "I took action noop.\nI see:\n- a wall 1 step to my north",
    "Possible game actions are: move forward, pick up, move left, move right, move back.\n"
    "My mission is: get a yellow key.\nI see:\n- a red key 1 step ahead of me\n"
    "- a grey wall 1 step behind me\n- a red ball 4 steps ahead of me to the right\n"
    "I am carrying nothing.",
]
ACTIONS = ["move forward", "go", "pick up the yellow key, then move left twice", "move back"]


def images(seed: int = 0, n: int = 2) -> np.ndarray:
    return np.random.RandomState(seed).randint(0, 256, (n, 40, 40, 3), dtype=np.uint8)


def scorer(lm, mode="prefix", norm="sum", value_input="last", **prompt_kw) -> ActionScorer:
    pb = PromptBuilder(lm.processor, lm.family, **prompt_kw)
    return ActionScorer(lm.model, lm.processor, lm.family, pb, mode=mode, action_norm=norm,
                        value_input=value_input)


def direct_loglik(lm, prompt_text: str, add_special: bool, action: str, image) -> float:
    """Teacher forcing with the model's own forward and full logits.

    The action ends the prompt after a space, so its tokens are the last
    len(tokenize(" " + action)) tokens (byte-level BPE splits at spaces).
    """
    from PIL import Image

    tok = lm.tokenizer
    n = len(tok(" " + action, add_special_tokens=False)["input_ids"])
    if lm.family.name == "idefics":
        ids = torch.tensor([tok(prompt_text, add_special_tokens=False)["input_ids"]])
        # The processor's own interleaved-list path, for the pixels only.
        pv = lm.processor(text=[[Image.fromarray(image), "x"]], return_tensors="pt")["pixel_values"]
        seen = (ids == tok.convert_tokens_to_ids("<image>")).cumsum(-1) > 0
        kw = dict(input_ids=ids, attention_mask=torch.ones_like(ids), pixel_values=pv,
                  image_attention_mask=seen.long()[..., None])
    elif lm.family.is_vlm:
        kw = dict(lm.processor(text=[prompt_text], images=[[Image.fromarray(image)]],
                               return_tensors="pt", add_special_tokens=add_special))
        ids = kw["input_ids"]
    else:
        kw = dict(tok(prompt_text, return_tensors="pt", add_special_tokens=add_special))
        ids = kw["input_ids"]
    with torch.no_grad():
        logp = lm.model(**kw).logits[0].double().log_softmax(-1)  # exact softmax, fp32 model
    t = ids.shape[1]
    return float(sum(logp[i - 1, ids[0, i]] for i in range(t - n, t)))


@pytest.mark.slow
@pytest.mark.parametrize("family", FAMILIES, ids=FAMILIES)
def test_prefix_equals_full_equals_teacher_forcing(loaded, family):
    lm = loaded(family)
    imgs = images()
    with torch.no_grad():
        fast = scorer(lm, "prefix").score(imgs, TEXTS, ACTIONS)
        ref = scorer(lm, "full").score(imgs, TEXTS, ACTIONS)
    assert fast.log_likelihoods.shape == (2, len(ACTIONS))
    torch.testing.assert_close(fast.log_likelihoods, ref.log_likelihoods, atol=1e-5, rtol=0)
    torch.testing.assert_close(fast.value_hidden, ref.value_hidden, atol=1e-5, rtol=0)
    assert torch.equal(fast.num_tokens, ref.num_tokens)
    # Multi-token actions of different lengths really are in the batch.
    assert fast.num_tokens[0].min() == 1 and fast.num_tokens[0].max() >= 5
    pb = PromptBuilder(lm.processor, lm.family)
    for b, text in enumerate(TEXTS):
        prompts = pb.build(text, ACTIONS)
        for a, action in enumerate(ACTIONS):
            want = direct_loglik(lm, prompts[a].text, prompts[a].add_special_tokens, action,
                                 imgs[b])
            assert abs(float(ref.log_likelihoods[b, a]) - want) < 1e-5, (b, action)


@pytest.mark.slow
@pytest.mark.parametrize("family", FAMILIES, ids=FAMILIES)
def test_value_inputs_agree_between_prefix_and_full_scoring(loaded, family):
    """``mean`` / ``last+mean`` value features: the packed prefix path equals the
    one-forward-per-action reference; ``last+mean`` is ``last`` then ``mean``."""
    lm = loaded(family)
    imgs = images()
    out = {}
    with torch.no_grad():
        for vi in ("last", "mean", "last+mean"):
            fast = scorer(lm, "prefix", value_input=vi).score(imgs, TEXTS, ACTIONS)
            ref = scorer(lm, "full", value_input=vi).score(imgs, TEXTS, ACTIONS)
            torch.testing.assert_close(fast.value_hidden, ref.value_hidden, atol=1e-5, rtol=0)
            out[vi] = fast.value_hidden
    hidden = out["last"].shape[1]
    assert out["last+mean"].shape == (2, 2 * hidden)
    torch.testing.assert_close(out["last+mean"], torch.cat([out["last"], out["mean"]], -1))
    assert not torch.allclose(out["mean"], out["last"], atol=1e-3)


@pytest.mark.parametrize("family", [f for f in FAMILIES if f != "llama"],
                         ids=[f for f in FAMILIES if f != "llama"])
def test_the_image_changes_the_scores(loaded, family):
    lm = loaded(family)
    with torch.no_grad():
        s = scorer(lm)
        a = s.score(images(0), TEXTS, ACTIONS).log_likelihoods
        b = s.score(images(1), TEXTS, ACTIONS).log_likelihoods
        blind = scorer(lm, use_image=False).score(images(0), TEXTS, ACTIONS).log_likelihoods
    assert (a - b).abs().max() > 1e-4
    assert (a - blind).abs().max() > 1e-4


def test_no_image_scores_do_not_depend_on_the_image(loaded):
    lm = loaded("idefics")
    s = scorer(lm, use_image=False)
    with torch.no_grad():
        a = s.score(images(0), TEXTS, ACTIONS).log_likelihoods
        b = s.score(images(1), TEXTS, ACTIONS).log_likelihoods
        full = scorer(lm, "full", use_image=False).score(None, TEXTS, ACTIONS).log_likelihoods
    assert torch.equal(a, b)
    torch.testing.assert_close(a, full, atol=1e-5, rtol=0)


def test_bpe_merge_across_the_template_boundary_counts_for_the_action(loaded):
    # "...would be to mo" + "ve forward" tokenizes as "Ġmove", "Ġforward": the merged
    # token holds action characters, so it is one of the action's own tokens.
    lm = loaded("idefics")
    tpl = "Based on the information provided, the next best action would be to mo{}"
    tok = lm.tokenizer
    assert tok.convert_ids_to_tokens(tok(" move forward", add_special_tokens=False)["input_ids"]
                                     ) == ["Ġmove", "Ġforward"]
    with torch.no_grad():
        merged = scorer(lm, action_template=tpl).score(images(), TEXTS, ["ve forward"])
        whole = scorer(lm).score(images(), TEXTS, ["move forward"])
        full = scorer(lm, "full", action_template=tpl).score(images(), TEXTS, ["ve forward"])
    assert merged.num_tokens.tolist() == [[2], [2]]
    # Same token sequence either way, so the same log-likelihood.
    torch.testing.assert_close(merged.log_likelihoods, whole.log_likelihoods, atol=1e-5, rtol=0)
    torch.testing.assert_close(merged.log_likelihoods, full.log_likelihoods, atol=1e-5, rtol=0)


def test_text_after_the_action_is_not_scored(loaded):
    lm = loaded("llava")
    with torch.no_grad():
        mid = scorer(lm, action_template="I will {} now, surely.").score(images(), TEXTS, ACTIONS)
        ref = scorer(lm, "full", action_template="I will {} now, surely.").score(
            images(), TEXTS, ACTIONS)
    want = [len(lm.tokenizer(" " + a, add_special_tokens=False)["input_ids"]) for a in ACTIONS]
    assert mid.num_tokens[0].tolist() == want
    torch.testing.assert_close(mid.log_likelihoods, ref.log_likelihoods, atol=1e-5, rtol=0)


def test_action_norms_divide_by_token_and_word_counts(loaded):
    lm = loaded("idefics")
    with torch.no_grad():
        total = scorer(lm, norm="sum").score(images(), TEXTS, ACTIONS)
        per_tok = scorer(lm, norm="token").score(images(), TEXTS, ACTIONS).log_likelihoods
        per_word = scorer(lm, norm="word").score(images(), TEXTS, ACTIONS).log_likelihoods
    words = torch.tensor([len(a.split()) for a in ACTIONS], dtype=torch.float32)
    torch.testing.assert_close(per_tok, total.log_likelihoods / total.num_tokens)
    torch.testing.assert_close(per_word, total.log_likelihoods / words)


LORA_FAMILIES = ["idefics", "llava", "qwen2_vl", "qwen2_5_vl", "qwen3_vl", "gemma3"]


@pytest.mark.slow
@pytest.mark.parametrize("family", LORA_FAMILIES, ids=LORA_FAMILIES)
def test_lora_gradients_through_the_prefix_equal_the_full_path(tiny_model_dir, family):
    lm = load_model(str(tiny_model_dir(family)))
    peft_model = apply_lora(lm.model, lm.family, r=4)
    params = lora_parameters(peft_model)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():  # non-zero B so that A gets gradients too
        for p in params:
            p.copy_(torch.randn(p.shape, generator=gen) * 0.1)
    weights = torch.randn(2, len(ACTIONS), generator=gen)
    grads = {}
    for mode in ("prefix", "full"):
        pb = PromptBuilder(lm.processor, lm.family)
        s = ActionScorer(peft_model, lm.processor, lm.family, pb, mode=mode)
        peft_model.zero_grad()
        out = s.score(images(), TEXTS, ACTIONS)
        ((out.log_likelihoods * weights).sum() + out.value_hidden.sum()).backward()
        # (LLaVA's last vision layer feeds nothing: its adapters get no gradient.)
        grads[mode] = torch.cat([torch.zeros(p.numel()) if p.grad is None else p.grad.flatten()
                                 for p in params])
    assert grads["full"].abs().max() > 0
    rel = (grads["prefix"] - grads["full"]).norm() / grads["full"].norm()
    assert rel < 1e-4
    assert all(not p.requires_grad for n, p in peft_model.named_parameters() if "lora_" not in n)


def test_bad_options_are_user_errors(loaded):
    lm = loaded("idefics")
    pb = PromptBuilder(lm.processor, lm.family)
    with pytest.raises(VlmAgentError, match="scoring"):
        ActionScorer(lm.model, lm.processor, lm.family, pb, mode="fast")
    with pytest.raises(VlmAgentError, match="norm"):
        ActionScorer(lm.model, lm.processor, lm.family, pb, action_norm="mean")
    with pytest.raises(VlmAgentError, match="value input"):
        ActionScorer(lm.model, lm.processor, lm.family, pb, value_input="first")
    with pytest.raises(VlmAgentError, match="placeholder"):
        PromptBuilder(lm.processor, lm.family, action_template="no placeholder")


def test_idefics_chat_template_gets_its_image_tokens_and_bos(tiny_idefics_dir):
    # A template in the style of the instruct checkpoints: bare "<image>", no "<s>".
    lm = load_model(str(tiny_idefics_dir))
    lm.processor.chat_template = (
        "{% for m in messages %}{{ m['role'] | capitalize }}:{% for p in m['content'] %}"
        "{% if p['type'] == 'image' %}<image>{% else %}{{ p['text'] }}{% endif %}{% endfor %}"
        "<end_of_utterance>\n{% endfor %}{% if add_generation_prompt %}Assistant:{% endif %}"
    )
    chat = PromptBuilder(lm.processor, lm.family).build(TEXTS[0], ACTIONS)[0].text
    assert chat.startswith("<s>User:<fake_token_around_image><image><fake_token_around_image>I am")
    assert chat.endswith("<end_of_utterance>\nAssistant: Based on the information provided, the "
                         "next best action would be to move forward")
    with torch.no_grad():
        fast = scorer(lm).score(images(), TEXTS, ACTIONS).log_likelihoods
        ref = scorer(lm, "full").score(images(), TEXTS, ACTIONS).log_likelihoods
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=0)
