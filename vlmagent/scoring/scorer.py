""":class:`ActionScorer`: the scoring jobs composed over one model (package doc)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from vlmagent.errors import VlmAgentError
from vlmagent.models.cross_attention import CrossAttentionImage
from vlmagent.models.families import Family
from vlmagent.models.rows import shared_prefix_length
from vlmagent.prompts import PromptBuilder
from vlmagent.scoring.encoding import EncodedStates, PromptEncoder
from vlmagent.scoring.forward import ScoringForward, frozen_lower_layers
from vlmagent.scoring.likelihood import (
    ACTION_NORMS,
    VALUE_INPUTS,
    ScoreOutput,
    action_sums,
    score_output,
    token_logprobs,
    value_features,
    value_input_size,
    warped_logprobs,
)
from vlmagent.scoring.model import ModelParts
from vlmagent.scoring.packing import RowPacker, check_prefix_attention

SCORING_MODES = ("prefix", "full")


class ActionScorer:
    """Scores action prompts with a (possibly LoRA-wrapped) Hugging Face model.

    ``mode``, ``action_norm`` and ``value_input`` are read at every call (they may be
    switched after the scorer is built); the jobs are its parts: ``encoder``
    (:class:`~vlmagent.scoring.encoding.PromptEncoder`), ``packer``
    (:class:`~vlmagent.scoring.packing.RowPacker`) and ``forward``
    (:class:`~vlmagent.scoring.forward.ScoringForward`), the LM-head math being the
    functions of :mod:`vlmagent.scoring.likelihood`.
    """

    def __init__(
        self,
        model: Any,
        processor: Any,
        family: Family,
        prompts: PromptBuilder,
        *,
        mode: str = "prefix",
        action_norm: str = "sum",
        value_input: str = "last",
        keep_lower: bool = False,
    ) -> None:
        if value_input not in VALUE_INPUTS:
            raise VlmAgentError(
                f"unknown value input {value_input!r}; choose {', '.join(VALUE_INPUTS)}"
            )
        if mode not in SCORING_MODES:
            raise VlmAgentError(f"unknown scoring {mode!r}; choose {', '.join(SCORING_MODES)}")
        if action_norm not in ACTION_NORMS:
            raise VlmAgentError(
                f"unknown action norm {action_norm!r}; choose {', '.join(ACTION_NORMS)}"
            )
        self.parts = ModelParts(model)
        self.processor = processor
        self.tokenizer = getattr(processor, "tokenizer", processor)
        self.family = family
        self.mode = mode
        self.action_norm = action_norm
        self.value_input = value_input
        #: The image inputs of a family that cross-attends to the image, else None.
        self.cross_attention = (CrossAttentionImage(self.hf_model, processor)
                                if family.cross_attends_image else None)
        self.encoder = PromptEncoder(processor, family, prompts, self.cross_attention)
        self.packer = RowPacker(self.parts, family, self.tokenizer)
        if mode == "prefix":
            check_prefix_attention(self.parts.text_config())
        # With ``keep_lower`` (prefix scoring only), the output of the frozen layers below
        # the adapters is kept per state (:attr:`frozen_lower`).
        frozen = frozen_lower_layers(self.hf_model) if keep_lower and mode == "prefix" else None
        self.forward = ScoringForward(self.parts, family, self.packer, self.cross_attention,
                                      frozen)

    # ----------------------------------------------------------------- model parts
    @property
    def model(self) -> Any:
        return self.parts.model

    @property
    def prompts(self) -> PromptBuilder:
        return self.encoder.prompts

    @property
    def frozen_lower(self) -> Any:
        """The frozen layers below the adapters whose output is kept per state, or None."""
        return self.forward.frozen_lower

    @property
    def hf_model(self) -> Any:
        """The transformers model under any peft wrapper (LoRA layers are inside it)."""
        return self.parts.hf_model

    @property
    def hidden_size(self) -> int:
        return self.parts.hidden_size

    @property
    def value_size(self) -> int:
        """Width of the value head's input (see ``VALUE_INPUTS``)."""
        return value_input_size(self.hidden_size, self.value_input)

    @property
    def _dtype(self) -> torch.dtype:
        return self.parts.dtype

    @property
    def _device(self) -> torch.device:
        return self.parts.device

    def _lm_head(self) -> Any:
        return self.parts.lm_head()

    def _image_token_id(self) -> int:
        return self.parts.image_token_id()

    def _pad_id(self) -> int:
        return self.packer.pad_id()

    def _model_images(self, images: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Image inputs as the model's forward takes them, on its device."""
        return self.forward.model_images(images)

    # ----------------------------------------------------------------- encoding
    def encode(self, images: Any, texts: Sequence[str], actions: Sequence[str]) -> EncodedStates:
        """Tokenize the prompts of B states (and prepare their images)."""
        return self.encoder.encode(images, texts, actions)

    def encode_generation(self, images: Any, prompts: Sequence[Any]) -> EncodedStates:
        """:meth:`PromptEncoder.encode_generation
        <vlmagent.scoring.encoding.PromptEncoder.encode_generation>`."""
        return self.encoder.encode_generation(images, prompts)

    def with_continuations(self, enc: EncodedStates, tokens: Sequence[Sequence[int]]
                           ) -> EncodedStates:
        """``enc`` (from :meth:`encode_generation`) with each state's continuation set to
        ``tokens[b]``: what teacher forcing scores."""
        return self.encoder.with_continuations(enc, tokens)

    # ----------------------------------------------------------------- scoring
    def _token_logprobs(self, hidden: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """log P(target | hidden) for N rows (:func:`~vlmagent.scoring.likelihood.
        token_logprobs`). (N,)"""
        return token_logprobs(self._lm_head(), hidden, targets)

    def score_encoded(self, enc: EncodedStates) -> ScoreOutput:
        """Scores of already encoded states (grad mode is the caller's)."""
        if self.mode == "prefix":
            return self._score_prefix(enc)
        return self._score_full(enc)

    def score(self, images: Any, texts: Sequence[str], actions: Sequence[str]) -> ScoreOutput:
        """Encode and score: ``images`` (B, H, W, 3) uint8 (ignored without images)."""
        return self.score_encoded(self.encode(images, texts, actions))

    def _score_full(self, enc: EncodedStates) -> ScoreOutput:
        rows, values, choices = [], [], []
        for b in range(enc.batch_size):
            row = []
            for a in range(enc.num_actions):
                ids, hidden = self.forward.prompt_hidden(enc, b, a)  # (1, T), (T, H)
                s, e = enc.act_start[b][a], enc.act_end[b][a]
                row.append(self._token_logprobs(hidden[s - 1:e - 1], ids[0, s:e]).sum())
                if a == 0:
                    values.append(value_features(hidden[None], [enc.value_pos[b]],
                                                 self.value_input)[0])
                    choices.append(hidden[shared_prefix_length(enc, b) - 1])
            rows.append(torch.stack(row))
        out = score_output(torch.stack(rows), enc, torch.stack(values), self.action_norm)
        out.choice_hidden = torch.stack(choices).float()
        return out

    def _score_prefix(self, enc: EncodedStates) -> ScoreOutput:
        hidden, packed, lower = self.forward.packed_hidden(enc)
        dev = self._device
        value_h = value_features(hidden, enc.value_pos, self.value_input)  # (B, H) or (B, 2H)
        tb, tsrc, tp, trow = packed.targets.to(dev)  # (4, N): one copy
        lp = self._token_logprobs(hidden[tb, tsrc], packed.ids.to(dev)[tb, tp])  # (N,)
        b_count, a_count = enc.batch_size, enc.num_actions
        sums = action_sums(lp, trow, b_count * a_count)
        out = score_output(sums.view(b_count, a_count), enc, value_h, self.action_norm)
        out.lower = lower
        last = torch.tensor([p - 1 for p in packed.plen], device=dev)
        out.choice_hidden = hidden[torch.arange(b_count, device=dev), last].float()
        return out

    def value_hidden(self, enc: EncodedStates) -> torch.Tensor:
        """The value head's input alone (B, H) or (B, 2H), fp32: the forward of the
        states' rows (prefix: packed; full: each state's first prompt) without the LM
        head. What a critic with adapters of its own reads (its adapters active)."""
        if self.mode == "prefix":
            hidden, _, _ = self.forward.packed_hidden(enc)
            return value_features(hidden, enc.value_pos, self.value_input).float()
        rows = []
        for b in range(enc.batch_size):
            _, hidden = self.forward.prompt_hidden(enc, b, 0)
            rows.append(value_features(hidden[None], [enc.value_pos[b]], self.value_input)[0])
        return torch.stack(rows).float()

    def continuation_logprobs(self, enc: EncodedStates, warp: Any
                              ) -> tuple[torch.Tensor, torch.Tensor, ScoreOutput]:
        """Teacher forcing of one continuation per state (``enc`` has one "action" per
        state: a generated token sequence, :meth:`encode_generation` + the tokens): the
        packed forward of prefix scoring, each continuation token's log-probability under
        ``warp`` (logits (N, V) fp32 -> log-probabilities (N, V), the sampler's own
        transform), the per-token entropy of the warped distribution, both (N,) in the
        order of the states' tokens, and the value head's input (in the returned
        :class:`ScoreOutput`, whose ``log_likelihoods`` are the plain sums)."""
        if enc.num_actions != 1:
            raise ValueError("teacher forcing takes one continuation per state")
        hidden, packed, lower = self.forward.packed_hidden(enc)
        dev = self._device
        value_h = value_features(hidden, enc.value_pos, self.value_input)
        tb, tsrc, tp, trow = packed.targets.to(dev)
        lp, entropy = warped_logprobs(self._lm_head(), hidden[tb, tsrc],
                                      packed.ids.to(dev)[tb, tp], warp)  # (N,), (N,)
        sums = action_sums(lp, trow, enc.batch_size)
        out = score_output(sums.view(-1, 1), enc, value_h, self.action_norm)
        out.lower = lower
        return lp, entropy, out
