"""What scoring reads off the last hidden states: the action tokens' log-likelihoods
through the LM head, their sums per action (Eq. 1) and ``action_norm``, and the value
head's input.

``action_norm="token"``/``"word"`` divide by the action's token/word count (as TWOSOME
does); ``"sum"`` is Eq. 1. The paper's code instead averaged raw logits over template +
action tokens; we do Eq. 1 as written.

Logits are computed only where they are needed (the positions predicting action
tokens), with the model's ``lm_head`` on the decoder's hidden states: a prompt of
~250 tokens times a 32k vocabulary is otherwise most of the memory. They are computed in
fp32 at least (:func:`head_logits`), the log-softmax in float64.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from vlmagent.scoring.encoding import EncodedStates, LowerState

ACTION_NORMS = ("sum", "token", "word")
#: What the value head reads: the value token's hidden state, the mean over the state
#: prompt's tokens (start to value token), or both side by side.
VALUE_INPUTS = ("last", "mean", "last+mean")
#: Largest fp32 slice of an output-embedding matrix :func:`head_logits` makes at once
#: (64 MiB: 4096 vocabulary rows of a 4096-wide model), so a large bf16 ``lm_head`` is
#: never copied to fp32 whole.
LOGIT_CHUNK_BYTES = 64 * 2**20


@dataclass
class ScoreOutput:
    """What one scoring call returns."""

    #: (B, A) log-likelihoods after ``action_norm`` (the policy's logits), float64: a
    #: sum of many fp32 log-softmax terms is otherwise off by ~1e-5.
    log_likelihoods: torch.Tensor
    #: (B, H) fp32 hidden state of the value token.
    value_hidden: torch.Tensor
    #: (B, A) number of action tokens scored.
    num_tokens: torch.Tensor
    #: (B,) the states' :class:`LowerState` when the scorer keeps them (else None).
    lower: list[LowerState] | None = None
    #: (B, H) fp32 hidden state of the shared prefix's last token, the one every action's
    #: first token is predicted from (the end of the action template): what the model
    #: makes of the state where it chooses (the policy head's input, ``--policy-head``).
    choice_hidden: torch.Tensor | None = None


class _WideLinear(torch.autograd.Function):
    """``hidden @ weight.T + bias`` in at least fp32, ``chunk`` weight rows at a time.

    Only ``hidden`` (N x H, few rows) and the weight itself are kept for backward; the
    backward recomputes the fp32 slices, so no fp32 copy of the weight outlives a chunk.
    """

    @staticmethod
    def forward(ctx: Any, hidden: torch.Tensor, weight: torch.Tensor,
                bias: torch.Tensor | None, chunk: int) -> torch.Tensor:
        wide = torch.promote_types(torch.promote_types(hidden.dtype, weight.dtype),
                                   torch.float32)
        h = hidden.to(wide)
        out = torch.empty(*hidden.shape[:-1], weight.shape[0], dtype=wide,
                          device=hidden.device)  # (N, V)
        for i in range(0, weight.shape[0], chunk):
            out[..., i:i + chunk] = h @ weight[i:i + chunk].to(wide).T
        if bias is not None:
            out += bias.to(wide)
        ctx.save_for_backward(hidden, weight)
        ctx.chunk, ctx.wide = chunk, wide
        ctx.bias_dtype = None if bias is None else bias.dtype
        return out

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        hidden, weight = ctx.saved_tensors
        chunk, wide = ctx.chunk, ctx.wide
        grad = grad.to(wide)
        grad_h = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_h = torch.zeros(hidden.shape, dtype=wide, device=hidden.device)
            for i in range(0, weight.shape[0], chunk):
                grad_h += grad[..., i:i + chunk] @ weight[i:i + chunk].to(wide)
            grad_h = grad_h.to(hidden.dtype)
        if ctx.needs_input_grad[1]:
            g2, h2 = grad.reshape(-1, grad.shape[-1]), hidden.reshape(-1, hidden.shape[-1])
            grad_w = (g2.T @ h2.to(wide)).to(weight.dtype)
        if ctx.needs_input_grad[2]:
            grad_b = grad.reshape(-1, grad.shape[-1]).sum(0).to(ctx.bias_dtype)
        return grad_h, grad_w, grad_b, None


def _plain_linear(module: Any) -> bool:
    """A ``torch.nn.Linear`` whose forward is the plain one, with a floating weight (not a
    bitsandbytes layer, whose packed weight is an integer tensor, nor a LoRA wrapper)."""
    return (isinstance(module, torch.nn.Linear) and type(module).forward is torch.nn.Linear.forward
            and module.weight.is_floating_point())


def _linear_pieces(head: Any) -> list[Any] | None:
    """The plain linear maps whose outputs, concatenated, are ``head``'s output, or None
    for a head that is something else (left to its own forward).

    A plain ``nn.Linear`` is one piece. Idefics v1's ``IdeficsDecoupledLinear`` is
    ``F.linear(x, weight, bias)`` followed by its ``additional_fc`` (the added vocabulary:
    2 rows in idefics-9b) when ``out_additional_features > 0``: two pieces.
    """
    if _plain_linear(head):
        return [head]
    extra = int(getattr(head, "out_additional_features", 0) or 0)
    if not (isinstance(head, torch.nn.Linear) and head.weight.is_floating_point()):
        return None
    if extra == 0 and type(head).forward.__qualname__ == "IdeficsDecoupledLinear.forward":
        return [head]
    additional = getattr(head, "additional_fc", None)
    if extra > 0 and _plain_linear(additional):
        return [head, additional]
    return None


def head_logits(head: Any, hidden: torch.Tensor, chunk_bytes: int = LOGIT_CHUNK_BYTES
                ) -> torch.Tensor:
    """The output head's logits of ``hidden`` (N, H), in fp32 or wider. (N, V)

    A linear head (tied or not, with or without a bias) is applied as
    ``hidden.float() @ weight.float().T``, the weight converted ``chunk_bytes`` at a time;
    any other head (a LoRA-wrapped or quantized ``lm_head``) runs its own forward and
    its output is upcast.
    """
    pieces = _linear_pieces(head)
    if pieces is None:
        return head(hidden).float()
    outs = []
    for lin in pieces:
        rows = max(1, chunk_bytes // (4 * lin.weight.shape[1]))
        outs.append(_WideLinear.apply(hidden, lin.weight, lin.bias, rows))
    return outs[0] if len(outs) == 1 else torch.cat(outs, -1)


def token_logprobs(head: Any, hidden: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """log P(target | hidden) for N rows: ``head`` on only these rows. (N,)

    The logits are computed in fp32 (at least) from the model-dtype hidden states and
    weights (:func:`head_logits`): in bf16, ``lm_head`` in the model dtype rounds each
    logit to bf16 (spacing 0.06-0.125 at |logit| 8-32) before the log-softmax. The
    log-softmax runs in float64: in fp32 its rounding alone makes the two paths
    differ by ~1e-5 on a 10-token action; the rows are few, so it costs little.
    """
    logits = head_logits(head, hidden).double()  # (N, V)
    return logits.log_softmax(-1).gather(-1, targets[:, None]).squeeze(-1)


def warped_logprobs(head: Any, hidden: torch.Tensor, targets: torch.Tensor,
                    warp: Callable[[torch.Tensor], torch.Tensor]
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Each target's log-probability under ``warp`` (logits (N, V) fp32 ->
    log-probabilities (N, V), a sampler's own transform) and the entropy of the warped
    distribution, both (N,)."""
    logits = head_logits(head, hidden).float()  # (N, V)
    logp = warp(logits)
    lp = logp.gather(-1, targets[:, None]).squeeze(-1)  # (N,)
    # Tokens the warp removed (-inf) add nothing, and no NaN gradient either.
    finite = torch.where(torch.isfinite(logp), logp, torch.zeros((), device=logp.device))
    entropy = -(logp.exp() * finite).sum(-1)
    return lp, entropy


def action_sums(lp: torch.Tensor, rows: torch.Tensor, count: int) -> torch.Tensor:
    """Eq. 1's sums: the token log-likelihoods ``lp`` (N,) added up per (state, action)
    row ``rows`` (N,) (state-major, ``b * A + a``). (count,)"""
    return torch.zeros(count, device=lp.device, dtype=lp.dtype).index_add(0, rows, lp)


def value_input_size(hidden_size: int, value_input: str) -> int:
    """Width of the value head's input for a model of this hidden size."""
    return hidden_size * (2 if value_input == "last+mean" else 1)


def value_features(hidden: torch.Tensor, value_pos: Sequence[int], value_input: str
                   ) -> torch.Tensor:
    """The value head's input from the hidden states (B, L, H) of rows whose state
    prompt spans positions 0..value_pos[b] (every row starts with it)."""
    dev = hidden.device
    vpos = torch.tensor(list(value_pos), device=dev)
    last = hidden[torch.arange(hidden.shape[0], device=dev), vpos]  # (B, H)
    if value_input == "last":
        return last
    upto = torch.arange(hidden.shape[1], device=dev)[None, :] <= vpos[:, None]  # (B, L)
    w = upto.to(hidden.dtype)
    mean = (hidden * w[:, :, None]).sum(1) / w.sum(1, keepdim=True)  # (B, H)
    return mean if value_input == "mean" else torch.cat([last, mean], -1)


def score_output(lp_sum: torch.Tensor, enc: EncodedStates, value_h: torch.Tensor,
                 action_norm: str) -> ScoreOutput:
    """The :class:`ScoreOutput` of the sums ``lp_sum`` (B, A), normalised by
    ``action_norm``, and the value head's input ``value_h``."""
    n_tok = torch.tensor([[e - s for s, e in zip(rs, re_, strict=True)]
                          for rs, re_ in zip(enc.act_start, enc.act_end, strict=True)],
                         device=lp_sum.device)
    if action_norm == "token":
        lp_sum = lp_sum / n_tok
    elif action_norm == "word":
        lp_sum = lp_sum / torch.tensor(enc.n_words, device=lp_sum.device)
    return ScoreOutput(lp_sum, value_h.float(), n_tok)
