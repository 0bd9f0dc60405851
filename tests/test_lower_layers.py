"""``--lora-layers K``: adapters on the top K decoder layers only, and the frozen layers
below run once per state (vlmagent.models.layers, ActionScorer's kept LowerState).

Starting a forward from the kept hidden state must equal recomputing every layer, in
fp32 to 1e-6 (log-likelihoods, values and LoRA gradients), for every family, for states
computed now, replayed, and mixed in one batch; and a replayed forward must not run the
lower layers at all.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlmagent.errors import VlmAgentError
from vlmagent.models.layers import adapter_start, decoder_layers
from vlmagent.models.lora import apply_lora, lora_parameters, top_layer_targets
from vlmagent.prompts import PromptBuilder
from vlmagent.scoring import ActionScorer, merge_encoded
from vlmagent.testing.tiny import TINY_FAMILIES

FAMILIES = list(TINY_FAMILIES)
TEXTS = [
    "I took action move south.\nI see:\n- a trap 1 step to my east\n- the goal 3 steps to my "
    "south-east",
    "Possible game actions are: move forward, pick up, move left, move right, move back.\n"
    "My mission is: go to the red ball.\nI see:\n- a grey box 2 steps ahead of me\n"
    "- a red ball 5 steps behind me to the left\nI am carrying nothing.",
    "I took action noop.\nI see:\n- a wall 1 step to my north\n- a wall 1 step to my west",
]
ACTIONS = ["move forward", "pick up", "move left", "move back"]


@pytest.fixture(scope="module")
def adapted(tiny_model_dir):
    """``adapted(family) -> (keeping scorer, reference scorer)`` over two copies of the
    tiny model with the same non-zero adapters on the top layer."""
    from vlmagent.models.loading import load_model

    cache = {}

    def get(family):
        if family not in cache:
            pair = []
            for keep in (True, False):
                lm = load_model(str(tiny_model_dir(family)))
                peft = apply_lora(lm.model, lm.family, r=4, layers=1)
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(0)
                    for p in lora_parameters(peft):
                        p.data.normal_(0, 0.1)
                pb = PromptBuilder(lm.processor, lm.family)
                pair.append(ActionScorer(peft, lm.processor, lm.family, pb, keep_lower=keep))
            cache[family] = tuple(pair)
        return cache[family]

    return get


def images(n: int, seed: int = 0) -> np.ndarray:
    return np.random.RandomState(seed).randint(0, 256, (n, 40, 40, 3), dtype=np.uint8)


@pytest.mark.slow
@pytest.mark.parametrize("family", FAMILIES, ids=FAMILIES)
def test_replaying_the_frozen_layers_equals_recomputing_them(adapted, family) -> None:
    keep, ref = adapted(family)
    assert keep.frozen_lower is not None and keep.frozen_lower.start == 1
    imgs = images(3)
    enc = keep.encode(imgs, TEXTS, ACTIONS)
    with torch.no_grad():
        expected = ref.score(imgs, TEXTS, ACTIONS)
        first = keep.score_encoded(enc)  # computes every LowerState
        enc.lower = first.lower
        again = keep.score_encoded(enc)  # starts at the adapted layer
        # Two states known, one new, in another order (another padded length too).
        new = keep.encode(images(1, seed=5), TEXTS[:1], ACTIONS)
        mixed = merge_encoded([enc.select(2), new, enc.select(0)])
        mixed_out = keep.score_encoded(mixed)
        mixed_ref = ref.score(np.concatenate([imgs[2:], images(1, seed=5), imgs[:1]]),
                              [TEXTS[2], TEXTS[0], TEXTS[0]], ACTIONS)
    for out in (first, again):
        torch.testing.assert_close(out.log_likelihoods, expected.log_likelihoods,
                                   atol=1e-6, rtol=0)
        torch.testing.assert_close(out.value_hidden, expected.value_hidden, atol=1e-6, rtol=0)
    torch.testing.assert_close(mixed_out.log_likelihoods, mixed_ref.log_likelihoods,
                               atol=1e-6, rtol=0)
    assert all(st.hidden.shape[-1] == keep.hidden_size for st in first.lower)


@pytest.mark.slow
@pytest.mark.parametrize("family", ["idefics", "llava", "qwen2_5_vl", "gemma3"])
def test_lora_gradients_through_a_replayed_forward_equal_recomputing(adapted, family) -> None:
    keep, ref = adapted(family)
    imgs = images(3)
    enc = keep.encode(imgs, TEXTS, ACTIONS)
    with torch.no_grad():
        enc.lower = keep.score_encoded(enc).lower

    def grads(scorer, e):
        params = lora_parameters(scorer.model)
        scorer.model.zero_grad(set_to_none=True)
        out = scorer.score_encoded(e)
        loss = (out.log_likelihoods.logsumexp(-1).sum() + out.log_likelihoods[:, 1].sum()
                + out.value_hidden.pow(2).sum())
        loss.backward()
        return torch.cat([p.grad.flatten() for p in params])

    g_keep = grads(keep, enc)
    g_ref = grads(ref, ref.encode(imgs, TEXTS, ACTIONS))
    assert float(g_ref.norm()) > 0
    assert float((g_keep - g_ref).norm() / g_ref.norm()) < 1e-6


def test_a_replayed_forward_does_not_run_the_lower_layers(adapted) -> None:
    keep, _ = adapted("idefics")
    layers = decoder_layers(keep.hf_model)
    lower_attention = dict(keep.hf_model.named_modules())[f"{layers.path}.0.self_attn"]
    calls = []
    handle = lower_attention.register_forward_hook(lambda *a: calls.append(1))
    try:
        imgs = images(2)
        enc = keep.encode(imgs, TEXTS[:2], ACTIONS)
        with torch.no_grad():
            enc.lower = keep.score_encoded(enc).lower
            assert len(calls) == 1  # computed once
            keep.score_encoded(enc)
            keep.score_encoded(enc)
        assert len(calls) == 1  # never again
    finally:
        handle.remove()


def test_top_layer_targets_keep_the_top_layers_of_the_language_model(loaded) -> None:
    lm = loaded("idefics")
    layers = decoder_layers(lm.model)
    names = top_layer_targets(lm.model, ["q_proj", "k_proj", "v_proj"], 1)
    top = layers.count - 1
    assert names and all(layers.layer_of(n) == top for n in names)
    assert any("gated_cross_attn_layers" in n for n in names)  # Idefics v1's block too
    # K = the depth: every decoder layer, but still never the vision tower.
    every = top_layer_targets(lm.model, ["q_proj", "k_proj", "v_proj"], layers.count)
    assert {layers.layer_of(n) for n in every} == set(range(layers.count))
    assert not any("vision" in n or "perceiver" in n for n in every)
    # More layers than the model has is a user error, not a silent "all of them".
    with pytest.raises(VlmAgentError, match=f"has {layers.count} decoder layers"):
        top_layer_targets(lm.model, ["q_proj"], 99)
    with pytest.raises(VlmAgentError, match="matched no module"):
        top_layer_targets(lm.model, ["no_such_proj"], 1)


def test_no_frozen_part_when_the_adapters_reach_the_bottom(tiny_model_dir) -> None:
    from vlmagent.models.loading import load_model

    lm = load_model(str(tiny_model_dir("llava")))
    peft = apply_lora(lm.model, lm.family, r=4)  # the default targets: every layer
    assert adapter_start(peft.get_base_model(), decoder_layers(peft.get_base_model())) == 0
    scorer = ActionScorer(peft, lm.processor, lm.family, PromptBuilder(lm.processor, lm.family),
                          keep_lower=True)
    assert scorer.frozen_lower is None


def test_negative_lora_layers_is_a_user_error() -> None:
    from vlmagent.agents.config import VLMConfig

    with pytest.raises(VlmAgentError, match="lora_layers"):
        VLMConfig(lora_layers=-1)
