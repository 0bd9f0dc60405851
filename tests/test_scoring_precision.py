"""What the GPU path (bf16, FlashAttention) changes in scoring, checked on the CPU.

- The scored rows' logits are computed in fp32 from bf16 hidden states and weights
  (``head_logits``), not in bf16 and upcast afterwards: closer to the exact fp64
  log-softmax of the same bf16 inputs by orders of magnitude, unchanged in fp32, the
  same with the weight converted in chunks, and with the same gradients.
- FlashAttention cannot take the packed path's 4D mask: the prefix scorer refuses it.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlmagent.errors import VlmAgentError
from vlmagent.models.loading import load_model
from vlmagent.prompts import PromptBuilder
from vlmagent.scoring import ActionScorer, head_logits

TEXTS = ["I took action noop.\nI see:\n- a wall 1 step to my north",
         "My mission is: get a yellow key.\nI see:\n- a red key 1 step ahead of me"]
ACTIONS = ["move forward", "pick up", "go left twice"]
#: Scales the tiny models' lm_head so that the logits reach the magnitudes of a trained
#: LM (|logit| 8-32, where the bf16 spacing is 0.06-0.125); the random tiny heads give
#: |logit| < 1.
LOGIT_SCALE = 48.0


def _scorer(lm, mode: str = "prefix") -> ActionScorer:
    return ActionScorer(lm.model, lm.processor, lm.family, PromptBuilder(lm.processor, lm.family),
                        mode=mode)


def _scored_rows(scorer: ActionScorer) -> tuple[torch.Tensor, torch.Tensor]:
    """The hidden states and targets that one real prefix-scoring call hands to the head."""
    seen = []
    inner = scorer._token_logprobs

    def keep(hidden: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        seen.append((hidden, targets))
        return inner(hidden, targets)

    scorer._token_logprobs = keep  # an instance attribute: only this scorer
    images = np.random.RandomState(0).randint(0, 256, (2, 40, 40, 3), dtype=np.uint8)
    with torch.no_grad():
        scorer.score(images, TEXTS, ACTIONS)
    del scorer._token_logprobs
    return seen[0]


def _logprobs_fp64(head: torch.nn.Linear, hidden: torch.Tensor, targets: torch.Tensor
                   ) -> torch.Tensor:
    """The exact log-softmax of the given (bf16) hidden states and weights, in fp64."""
    logits = hidden.double() @ head.weight.double().T
    if head.bias is not None:
        logits = logits + head.bias.double()
    return logits.log_softmax(-1).gather(-1, targets[:, None]).squeeze(-1)


def _logprobs_model_dtype(head: torch.nn.Module, hidden: torch.Tensor, targets: torch.Tensor
                          ) -> torch.Tensor:
    """The previous computation: lm_head in the model dtype, upcast afterwards."""
    return head(hidden).double().log_softmax(-1).gather(-1, targets[:, None]).squeeze(-1)


@pytest.mark.parametrize("family", ["idefics", "llama"])
def test_bf16_logits_are_computed_in_fp32(tiny_model_dir, family):
    lm = load_model(str(tiny_model_dir(family)), dtype="bf16")
    scorer = _scorer(lm)
    head = scorer._lm_head()
    with torch.no_grad():
        head.weight.mul_(LOGIT_SCALE)  # bf16 stays bf16
    hidden, targets = _scored_rows(scorer)
    assert hidden.dtype == head.weight.dtype == torch.bfloat16
    with torch.no_grad():
        ref = _logprobs_fp64(head, hidden, targets)
        old = _logprobs_model_dtype(head, hidden, targets)
        new = scorer._token_logprobs(hidden, targets)
        top = float((hidden.double() @ head.weight.double().T).abs().max())
    old_err, new_err = float((old - ref).abs().max()), float((new - ref).abs().max())
    assert 8 < top < 64  # the regime the fix is about
    # Measured: old 0.02-0.06 (bf16 logit rounding), new ~1e-6 (fp32 accumulation).
    assert old_err > 5e-3
    assert new_err < 1e-4
    assert new_err < old_err / 100


def test_fp32_scores_are_unchanged(tiny_model_dir):
    lm = load_model(str(tiny_model_dir("idefics")))
    scorer = _scorer(lm)
    head = scorer._lm_head()
    hidden, targets = _scored_rows(scorer)
    assert hidden.dtype == torch.float32
    with torch.no_grad():
        old = _logprobs_model_dtype(head, hidden, targets)
        new = scorer._token_logprobs(hidden, targets)
    assert float((new - old).abs().max()) < 1e-6


@pytest.mark.parametrize("bias", [False, True])
def test_chunked_head_logits_and_gradients_match_one_fp64_matmul(bias):
    torch.manual_seed(0)
    head = torch.nn.Linear(48, 203, bias=bias).bfloat16()
    head.weight.requires_grad_(True)
    hidden = torch.randn(7, 48, dtype=torch.bfloat16, requires_grad=True)
    # 4 * 48 * 20 bytes: the 203 rows go 20 at a time (11 chunks, the last one short).
    out = head_logits(head, hidden, chunk_bytes=4 * 48 * 20)
    assert out.dtype == torch.float32 and out.shape == (7, 203)
    ref = hidden.detach().double() @ head.weight.detach().double().T
    if bias:
        ref = ref + head.bias.detach().double()
    assert float((out.detach().double() - ref).abs().max()) < 1e-5
    whole = head_logits(head, hidden)
    assert torch.allclose(out, whole, rtol=0, atol=1e-6)
    grad_out = torch.randn(7, 203)
    g_hidden, g_weight = torch.autograd.grad(out, (hidden, head.weight), grad_out)
    assert g_hidden.dtype == torch.bfloat16 and g_weight.dtype == torch.bfloat16
    ref_h = grad_out.double() @ head.weight.detach().double()
    ref_w = grad_out.double().T @ hidden.detach().double()
    assert torch.allclose(g_hidden.double(), ref_h, rtol=1e-2, atol=1e-2)
    assert torch.allclose(g_weight.double(), ref_w, rtol=1e-2, atol=1e-2)


def test_head_logits_gradcheck_in_fp64():
    from vlmagent.scoring import _WideLinear

    torch.manual_seed(0)
    hidden = torch.randn(3, 6, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(10, 6, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(10, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda h, w, b: _WideLinear.apply(h, w, b, 4),
                                    (hidden, weight, bias))


def test_tied_and_decoupled_heads_give_their_own_forward():
    from transformers.models.idefics.modeling_idefics import IdeficsDecoupledLinear

    torch.manual_seed(0)
    emb = torch.nn.Embedding(50, 16)
    tied = torch.nn.Linear(16, 50, bias=False)
    tied.weight = emb.weight  # tied input/output embeddings: one tensor
    decoupled = IdeficsDecoupledLinear(16, 50, out_additional_features=2, bias=False)
    plain_decoupled = IdeficsDecoupledLinear(16, 50, out_additional_features=0, bias=True)
    x = torch.randn(4, 16)
    for head in (tied, decoupled, plain_decoupled):
        with torch.no_grad():
            assert torch.allclose(head_logits(head, x), head(x), atol=1e-6)
    assert head_logits(decoupled, x).shape == (4, 52)
    # Anything else runs its own forward.
    other = torch.nn.Sequential(torch.nn.Linear(16, 50), torch.nn.Tanh())
    with torch.no_grad():
        assert torch.equal(head_logits(other, x), other(x))


def test_flash_attention_refuses_the_prefix_path(tiny_model_dir):
    lm = load_model(str(tiny_model_dir("idefics2")))
    full = _scorer(lm, mode="full")
    lm.model.config._attn_implementation = "flash_attention_2"  # copied to the sub-configs
    assert lm.model.config.get_text_config()._attn_implementation == "flash_attention_2"
    try:
        with pytest.raises(VlmAgentError, match="--scoring full") as err:
            _scorer(lm, mode="prefix")
        assert "flash_attention_2" in str(err.value) and "\n" not in str(err.value)
        # A scorer switched to prefix after construction refuses when it scores.
        full.mode = "prefix"
        images = np.zeros((1, 40, 40, 3), dtype=np.uint8)
        with pytest.raises(VlmAgentError, match="sdpa"):
            full.score(images, TEXTS[:1], ACTIONS)
    finally:
        lm.model.config._attn_implementation = "sdpa"
    assert _scorer(lm, mode="prefix").mode == "prefix"


def test_flash_attention_on_a_text_only_model_refuses_too(tiny_model_dir):
    lm = load_model(str(tiny_model_dir("llama")))
    lm.model.config._attn_implementation = "flash_attention_2"
    with pytest.raises(VlmAgentError, match="--scoring full"):
        _scorer(lm, mode="prefix")
    assert _scorer(lm, mode="full").mode == "full"
