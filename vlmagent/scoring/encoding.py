"""Prompts and images of B states x A actions into token ids and image inputs
(:class:`EncodedStates`), with the positions scoring reads: each action's own tokens and
the value head's token.

Only the action's OWN tokens count: those whose character span (``offset_mapping`` of
the fast tokenizer on the full prompt) overlaps the action text, so a BPE token that
merges the template's trailing space with the action's first word belongs to the
action.

The value head's input (``value_hidden``) is the last decoder hidden state of the
token holding the state prompt's last character (``?`` of "What's the next best
action?" by default): the last token of the user turn before any end-of-turn marker,
assistant header or action template. It comes from the prefix pass (no extra forward)
and depends on the state only, not on the action template or the action set.

Prompts are tokenized by us (for offsets). Families whose processor expands an image
placeholder into many tokens (Idefics2/3, SmolVLM, LLaVA) are run through the
processor once per state, and our tokenization of the text after the image is
spliced onto the processor's ids (checked to agree). A family that cross-attends to
the image (Idefics v1) keeps one ``<image>`` token, which needs no expansion; its image
inputs (pixels, features, per-token image mask) come from
:class:`~vlmagent.models.cross_attention.CrossAttentionImage`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vlmagent.errors import VlmAgentError
from vlmagent.models.cross_attention import CrossAttentionImage
from vlmagent.models.families import Family
from vlmagent.prompts import Prompt, PromptBuilder

_TEXT_KEYS = ("input_ids", "attention_mask", "token_type_ids", "mm_token_type_ids",
              "offset_mapping")


@dataclass
class LowerState:
    """What the frozen layers below the adapters make of one state's packed row
    (:class:`vlmagent.models.layers.FrozenLowerLayers`): a pure function of the state,
    kept on the CPU and reused by later forwards of the same state (it travels with the
    state's encoding, :attr:`EncodedStates.lower`)."""

    #: (L, H) the hidden state entering the first adapted layer, one row per token.
    hidden: torch.Tensor
    #: (S, D) the image features a cross-attending family's cross-attention reads (the
    #: vision tower and resampler are frozen too); None for the other families.
    image_features: torch.Tensor | None = None


@dataclass
class EncodedStates:
    """Token ids and image inputs of B states x A action prompts (no tensors on device)."""

    #: (B, A) token-id lists, image tokens expanded as the model sees them.
    seqs: list[list[list[int]]]
    #: (B, A) first action-token index and one past the last.
    act_start: list[list[int]]
    act_end: list[list[int]]
    #: (B,) index of the value head's token (same in every action's prompt).
    value_pos: list[int]
    #: (B, A) number of words of each action (for ``action_norm="word"``).
    n_words: list[list[int]]
    #: Batched image inputs (dim 0 = state), or None without images.
    image_inputs: dict[str, torch.Tensor] | None
    #: (B, A) families that cross-attend to the image only: 1 where a token may attend to
    #: the image (:meth:`CrossAttentionImage.token_mask`).
    image_masks: list[list[list[int]]] | None = None
    #: (B,) per state, what the frozen lower layers gave its packed row
    #: (:class:`LowerState`), kept from an earlier forward; None where not computed yet.
    lower: list[LowerState | None] | None = None

    def lower_states(self) -> list[LowerState | None]:
        """:attr:`lower`, one entry per state (None where unknown)."""
        return list(self.lower) if self.lower is not None else [None] * self.batch_size

    @property
    def batch_size(self) -> int:
        return len(self.seqs)

    @property
    def num_actions(self) -> int:
        return len(self.seqs[0])

    def select(self, b: int) -> EncodedStates:
        """State ``b`` alone (its image inputs keep a batch dimension of 1)."""
        images = None
        if self.image_inputs is not None:
            images = {k: v[b : b + 1] for k, v in self.image_inputs.items()}
        return EncodedStates(
            [self.seqs[b]], [self.act_start[b]], [self.act_end[b]], [self.value_pos[b]],
            [self.n_words[b]], images,
            None if self.image_masks is None else [self.image_masks[b]],
            [self.lower_states()[b]],
        )


def merge_encoded(parts: Sequence[EncodedStates]) -> EncodedStates:
    """Stack separately encoded states into one batch.

    Each state may have its own actions (the same number in every part): pretraining
    scores one different answer per sample this way, in one batched call.
    """
    if not parts:
        raise ValueError("nothing to merge")
    if len({p.num_actions for p in parts}) != 1:
        raise ValueError("every part must have the same number of actions")
    images = None
    if parts[0].image_inputs is not None:
        images = {k: torch.cat([p.image_inputs[k] for p in parts]) for k in parts[0].image_inputs}
    masks = None
    if parts[0].image_masks is not None:
        masks = [row for p in parts for row in p.image_masks]
    return EncodedStates(
        seqs=[row for p in parts for row in p.seqs],
        act_start=[row for p in parts for row in p.act_start],
        act_end=[row for p in parts for row in p.act_end],
        value_pos=[v for p in parts for v in p.value_pos],
        n_words=[row for p in parts for row in p.n_words],
        image_inputs=images,
        image_masks=masks,
        lower=[x for p in parts for x in p.lower_states()],
    )


def _value_position(offsets: Sequence[Sequence[int]], state_end: int, fallback: int,
                    cut: int, shift: int) -> int:
    """Index of the value head's token: the last one holding state-prompt characters (else
    ``fallback``), in the spliced sequence (tokens at or after ``cut``, the text after the
    image, move by ``shift``; those before it keep their index)."""
    state_tokens = _overlapping(offsets, 0, state_end)
    pos = state_tokens[-1] if state_tokens else fallback
    return pos if pos < cut else pos + shift


def _to_pil(image: Any):
    from PIL import Image

    if isinstance(image, Image.Image):
        return image
    arr = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    return Image.fromarray(arr.astype(np.uint8))


def _overlapping(offsets: Sequence[Sequence[int]], start: int, end: int) -> list[int]:
    """Indices of tokens whose (non-empty) character span overlaps [start, end)."""
    return [i for i, (s, e) in enumerate(offsets) if e > s and s < end and e > start]


class PromptEncoder:
    """Builds and tokenizes the prompts of states (module doc); runs no model."""

    def __init__(self, processor: Any, family: Family, prompts: PromptBuilder,
                 cross_attention: CrossAttentionImage | None) -> None:
        self.processor = processor
        self.tokenizer = getattr(processor, "tokenizer", processor)
        self.family = family
        self.prompts = prompts
        #: The image inputs of a family that cross-attends to the image, else None.
        self.cross_attention = cross_attention

    def encode(self, images: Any, texts: Sequence[str], actions: Sequence[str]) -> EncodedStates:
        """Tokenize the prompts of B states (and prepare their images)."""
        texts = list(texts)
        b_count, a_count = len(texts), len(actions)
        if a_count == 0:
            raise VlmAgentError("no actions to score")
        prompts = [self.prompts.build(t, actions) for t in texts]  # (B, A)
        ids, offs, image_inputs, heads, cut = self._tokenize(prompts, images)
        seqs, starts, ends, values, words = [], [], [], [], []
        for b in range(b_count):
            row_seq, row_s, row_e, row_w = [], [], [], []
            for a in range(a_count):
                k = b * a_count + a
                p: Prompt = prompts[b][a]
                shift = len(heads[b]) - cut[b]
                seq = heads[b] + ids[k][cut[b]:]
                own = _overlapping(offs[k], p.action_start, p.action_end)
                if not own or own[0] < cut[b]:
                    raise VlmAgentError(f"action {actions[a]!r} has no tokens of its own")
                row_seq.append(seq)
                row_s.append(own[0] + shift)
                row_e.append(own[-1] + 1 + shift)
                row_w.append(max(1, len(actions[a].split())))
                if a == 0:
                    values.append(_value_position(offs[k], p.state_end, own[0] - 1, cut[b],
                                                  shift))
            seqs.append(row_seq)
            starts.append(row_s)
            ends.append(row_e)
            words.append(row_w)
        return EncodedStates(seqs, starts, ends, values, words, image_inputs,
                             self._image_masks(seqs, image_inputs is not None))

    def encode_generation(self, images: Any, prompts: Sequence[Any]) -> EncodedStates:
        """Tokenize B generation prompts (:class:`~vlmagent.prompts.GenerationPrompt`),
        image tokens expanded as for scoring, as states with one empty continuation
        (``act_start == act_end`` = the prompt's length): the generating policy appends the
        tokens it writes (:meth:`with_continuations`)."""
        ids, offs, image_inputs, heads, cut = self._tokenize([[p] for p in prompts], images)
        seqs, values = [], []
        for b, p in enumerate(prompts):
            seqs.append([heads[b] + ids[b][cut[b]:]])
            values.append(_value_position(offs[b], p.state_end, len(ids[b]) - 1, cut[b],
                                          len(heads[b]) - cut[b]))
        ends = [[len(row[0])] for row in seqs]
        return EncodedStates(seqs, [list(e) for e in ends], ends, values, [[1]] * len(prompts),
                             image_inputs, self._image_masks(seqs, image_inputs is not None))

    def with_continuations(self, enc: EncodedStates, tokens: Sequence[Sequence[int]]
                           ) -> EncodedStates:
        """``enc`` (from :meth:`encode_generation`) with each state's continuation set to
        ``tokens[b]``: what teacher forcing scores."""
        seqs = [[row[0][:start[0]] + list(t)]
                for row, start, t in zip(enc.seqs, enc.act_start, tokens, strict=True)]
        return EncodedStates(seqs, [list(s) for s in enc.act_start],
                             [[len(row[0])] for row in seqs], list(enc.value_pos),
                             [[1] for _ in seqs], enc.image_inputs,
                             self._image_masks(seqs, enc.image_inputs is not None))

    def _tokenize(self, prompts: Sequence[Sequence[Any]], images: Any
                  ) -> tuple[list[list[int]], list[list[Any]], dict[str, torch.Tensor] | None,
                             list[list[int]], list[int]]:
        """B x A prompts (:class:`~vlmagent.prompts.Prompt` or ``GenerationPrompt``) through
        our tokenizer (ids and character offsets, flat in state-major order), and the images:
        returns ``(ids, offsets, image_inputs, heads, cut)``, where per state ``heads`` holds
        the processor's ids up to the text after the image (the image tokens expanded) and
        ``cut`` the index in OUR ids where that text starts (both empty/0 when the family
        expands nothing)."""
        b_count = len(prompts)
        flat = [p for row in prompts for p in row]
        add_special = flat[0].add_special_tokens
        enc = self.tokenizer(
            [p.text for p in flat], add_special_tokens=add_special,
            return_offsets_mapping=True,
        )
        ids = [list(x) for x in enc["input_ids"]]
        offs = [list(x) for x in enc["offset_mapping"]]
        use_image = flat[0].has_image
        pil = [_to_pil(images[b]) for b in range(b_count)] if use_image else None
        image_inputs = None
        heads: list[list[int]] = [[] for _ in range(b_count)]  # expanded ids before the tail
        cut = [0] * b_count  # index in OUR tokenization where the tail starts
        if use_image and self.family.processor_expands_image:
            image_inputs, heads, cut = self._expand_images(prompts, ids, offs, pil, add_special)
        elif use_image:
            image_inputs = self.cross_attention.pixel_inputs(pil)
        return ids, offs, image_inputs, heads, cut

    def _image_masks(self, seqs: list[list[list[int]]], use_image: bool
                     ) -> list[list[list[int]]] | None:
        """A cross-attending family's per-token image masks of ``seqs`` (else None)."""
        if self.cross_attention is None:
            return None
        return self.cross_attention.token_masks(seqs, use_image)

    def _expand_images(self, prompts, ids, offs, pil, add_special):
        """Processor ids of each state's first prompt; returns (inputs, heads, cut)."""
        b_count, a_count = len(prompts), len(prompts[0])
        first = [prompts[b][0].text for b in range(b_count)]
        out = self.processor(text=first, images=[[im] for im in pil], return_tensors="pt",
                             padding=True, add_special_tokens=add_special)
        image_text = self.family.image_text
        heads, cut = [], []
        for b in range(b_count):
            mask = out["attention_mask"][b].bool()
            proc_ids = out["input_ids"][b][mask].tolist()
            k = b * a_count
            text = prompts[b][0].text
            img_end = text.rfind(image_text) + len(image_text)
            before = _overlapping(offs[k], 0, img_end)
            c = before[-1] + 1 if before else 0
            tail = ids[k][c:]
            if len(tail) > len(proc_ids) or proc_ids[len(proc_ids) - len(tail):] != tail:
                raise VlmAgentError(
                    f"the {self.family.name} processor tokenizes the prompt differently from its "
                    "tokenizer; cannot locate the action tokens"
                )
            for a in range(1, a_count):
                if ids[k + a][:c] != ids[k][:c]:
                    raise VlmAgentError("action prompts of one state differ before the image")
            heads.append(proc_ids[: len(proc_ids) - len(tail)])
            cut.append(c)
        inputs = {k: v for k, v in out.items() if k not in _TEXT_KEYS and hasattr(v, "shape")}
        if self.family.flat_pixel_values:
            # (sum of patches, D) -> (B, patches, D): one image per state, all the same size.
            patches = inputs["image_grid_thw"].prod(-1)
            if len(set(patches.tolist())) != 1:
                raise VlmAgentError("all images of a batch must have the same size")
            inputs["pixel_values"] = inputs["pixel_values"].view(b_count, int(patches[0]), -1)
        return inputs, heads, cut
