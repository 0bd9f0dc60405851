"""Action log-likelihoods (Eq. 1) for a batch of states, fast and exact.

    log P(a_i | P, Q) = sum_j log P(w_j^i | P, Q, w_<j^i)

Only the action's OWN tokens count: those whose character span (``offset_mapping`` of
the fast tokenizer on the full prompt) overlaps the action text, so a BPE token that
merges the template's trailing space with the action's first word belongs to the
action. ``action_norm="token"``/``"word"`` divide by the action's token/word count
(as TWOSOME does); ``"sum"`` is Eq. 1. The paper's code instead averaged raw logits
over template + action tokens; we do Eq. 1 as written.

Two paths with the same result (tests assert it to 1e-5 in fp32):

- ``"prefix"`` (default): the A prompts of a state share a token prefix (image +
  state prompt + assistant header + action template). Each state is ONE packed row:
  the prefix once, then the A continuations one after another, scored in a single
  forward ("tree attention": a 4D mask lets an action's tokens see the prefix and
  their own earlier tokens only; explicit ``position_ids`` restart at the prefix
  length for every action). Nothing is run or stored per action, so the cost is
  about that of one prompt per state. Gradients flow through the shared prefix. (An
  earlier version ran the prefix with a KV cache and the continuations in a second
  call; one pass is 1.2x faster on the rollout at 1M parameters, no cache needed.)
- ``"full"`` (reference): one forward per (state, action) prompt, as the paper's code.

Logits are computed only where they are needed (the positions predicting action
tokens), with the model's ``lm_head`` on the decoder's hidden states: a prompt of
~250 tokens times a 32k vocabulary is otherwise most of the memory.

The value head's input (``value_hidden``) is the last decoder hidden state of the
token holding the state prompt's last character (``?`` of "What's the next best
action?" by default): the last token of the user turn before any end-of-turn marker,
assistant header or action template. It comes from the prefix pass (no extra forward)
and depends on the state only, not on the action template or the action set.

What the packed row must reproduce beyond the causal mask, per family (the full path
leaves it to the model's own forward, given the per-token modality types):

- Multimodal RoPE (Qwen2-VL, Qwen2.5-VL, Qwen3-VL): positions are 3-D (temporal, height,
  width). The prefix's come from the model's ``get_rope_index`` (an image's tokens get
  their grid coordinates; the text after it continues at max + 1 in all three); every
  action's continuation then restarts at the prefix's largest position + 1, in all three
  components alike, instead of at the prefix's token count (which is what 1-D models
  use and is wrong here: an image of h x w merged patches advances positions by
  max(h, w), not by h * w). They go to the model as ``position_ids`` of shape (3, B, L)
  with the 4D mask: its text model uses explicit 3-D positions as given and returns a
  prepared 4D mask unchanged (a 4th leading row, "text positions", is only read to
  build masks from packed 2-D position ids, which a 4D mask makes moot).
- Bidirectional image attention (Gemma 3): tokens of one image also see the image's
  later tokens, as ``token_type_ids`` make the model's own mask do.
- Sliding-window layers (Gemma 3; Qwen-VL with ``use_sliding_window``): a prepared 4D
  mask would be used as-is for every layer, so the text model gets a dict
  ``{"full_attention": mask, "sliding_attention": mask within the window}`` (the form
  the model's own mask mapping has), the window counted in unpacked positions.

Prompts are tokenized by us (for offsets). Families whose processor expands an image
placeholder into many tokens (Idefics2/3, SmolVLM, LLaVA) are run through the
processor once per state, and our tokenization of the text after the image is
spliced onto the processor's ids (checked to agree). A family that cross-attends to
the image (Idefics v1) keeps one ``<image>`` token, which needs no expansion; its image
inputs (pixels, features, per-token image mask) come from
:class:`~vlmagent.models.cross_attention.CrossAttentionImage`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vlmagent.errors import VlmAgentError
from vlmagent.models.cross_attention import CrossAttentionImage
from vlmagent.models.families import Family
from vlmagent.prompts import Prompt, PromptBuilder

SCORING_MODES = ("prefix", "full")
ACTION_NORMS = ("sum", "token", "word")
#: What the value head reads: the value token's hidden state, the mean over the state
#: prompt's tokens (start to value token), or both side by side.
VALUE_INPUTS = ("last", "mean", "last+mean")
_TEXT_KEYS = ("input_ids", "attention_mask", "token_type_ids", "mm_token_type_ids",
              "offset_mapping")


@dataclass
class LowerState:
    """What the frozen layers below the adapters make of one state's packed row
    (:class:`vlmagent.models.layers.FrozenLowerLayers`): a pure function of the state,
    kept on the CPU and reused by later forwards of the same state."""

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


def _value_position(offsets: Sequence[Sequence[int]], state_end: int, fallback: int,
                    cut: int, shift: int) -> int:
    """Index of the value head's token: the last one holding state-prompt characters (else
    ``fallback``), in the spliced sequence (tokens at or after ``cut``, the text after the
    image, move by ``shift``; those before it keep their index)."""
    state_tokens = _overlapping(offsets, 0, state_end)
    pos = state_tokens[-1] if state_tokens else fallback
    return pos if pos < cut else pos + shift


def value_input_size(hidden_size: int, value_input: str) -> int:
    """Width of the value head's input for a model of this hidden size."""
    return hidden_size * (2 if value_input == "last+mean" else 1)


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


@dataclass
class _Packed:
    """B states' packed rows (:meth:`ActionScorer._pack`), on the CPU."""

    rows: list[list[int]]
    plen: list[int]
    ids: torch.Tensor  # (B, L)
    pos: torch.Tensor  # (B, L) positions, restarting at the prefix length per action
    segment: torch.Tensor  # (B, L) -2 prefix, a on action a's continuation, -1 padding
    rope_pos: torch.Tensor  # (B, L), or (3, B, L) for M-RoPE
    targets: torch.Tensor  # (4, N) per scored token: state, source position, target, row
    has_images: bool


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


def _to_pil(image: Any):
    from PIL import Image

    if isinstance(image, Image.Image):
        return image
    arr = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    return Image.fromarray(arr.astype(np.uint8))


def _overlapping(offsets: Sequence[Sequence[int]], start: int, end: int) -> list[int]:
    """Indices of tokens whose (non-empty) character span overlaps [start, end)."""
    return [i for i, (s, e) in enumerate(offsets) if e > s and s < end and e > start]


#: Largest fp32 slice of an output-embedding matrix :func:`head_logits` makes at once
#: (64 MiB: 4096 vocabulary rows of a 4096-wide model), so a large bf16 ``lm_head`` is
#: never copied to fp32 whole.
LOGIT_CHUNK_BYTES = 64 * 2**20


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


def shared_prefix_length(enc: EncodedStates, b: int) -> int:
    """Tokens of state ``b``'s shared prefix in the packed row: the actions' longest
    common token prefix, but never past the first action token (its logit comes from the
    last prefix token)."""
    # commonprefix compares any sequences element-wise (not only paths).
    lcp = min(len(os.path.commonprefix(enc.seqs[b])), min(enc.act_start[b]))
    if lcp <= enc.value_pos[b]:
        raise VlmAgentError("the action prompts of a state diverge inside the state prompt")
    return lcp


def _check_prefix_attention(text_cfg: Any) -> None:
    """Refuse the packed prefix path on an attention kernel that cannot take its 4D
    tree mask: FlashAttention (``attn_implementation="flash_attention_2"``, or 3)
    takes only a 2D padding mask, so the actions' continuations would see each other
    and the scores would be silently wrong. The text model's setting is what counts
    (the vision tower gets no mask from us); transformers copies a top-level
    ``attn_implementation`` onto the sub-configs."""
    impl = getattr(text_cfg, "_attn_implementation", None)
    if isinstance(impl, str) and "flash" in impl:
        raise VlmAgentError(
            f"prefix scoring needs a 4D attention mask, which attn_implementation="
            f"{impl!r} cannot take; use --scoring full, or load the model with "
            "attn_implementation='sdpa'"
        )


def _value_features(hidden: torch.Tensor, value_pos: Sequence[int], value_input: str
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


def _same_image(ids: torch.Tensor, image_token_id: int) -> torch.Tensor:
    """(B, L, L) True where query and key are tokens of the same image: each run of
    image tokens is one image (as Gemma 3's ``get_block_sequence_ids_for_mask``)."""
    img = ids == image_token_id  # (B, L)
    starts = img & ~torch.nn.functional.pad(img, (1, 0))[:, :-1]
    block = torch.where(img, starts.long().cumsum(1), 0)  # 1, 2, ... on images, 0 else
    return (block[:, :, None] == block[:, None, :]) & (block[:, :, None] > 0)


def _layer_masks(allowed: torch.Tensor, pos: torch.Tensor, text_cfg: Any, dtype: torch.dtype,
                 dev: torch.device) -> Any:
    """The additive 4D mask (B, 1, L, L), or one per layer type when the text model
    has sliding-window layers: a prepared 4D mask is used as-is for every layer, so
    the window (``key > query - window`` in the model's masks) is applied here, on
    the unpacked positions ``pos`` (B, L)."""
    def additive(ok: torch.Tensor) -> torch.Tensor:
        return torch.zeros(ok.shape, dtype=dtype, device=dev).masked_fill(
            ~ok.to(dev), torch.finfo(dtype).min)[:, None]  # (B, 1, L, L)

    types = set(getattr(text_cfg, "layer_types", None) or ())
    window = getattr(text_cfg, "sliding_window", None)
    if "sliding_attention" not in types or not window:
        return additive(allowed)
    if types - {"full_attention", "sliding_attention"}:
        raise VlmAgentError(f"prefix scoring cannot build masks for layer types "
                            f"{sorted(types)}; use --scoring full")
    near = (pos[:, :, None] - pos[:, None, :]) < window  # (B, L, L)
    return {"full_attention": additive(allowed),
            "sliding_attention": additive(allowed & near)}


class ActionScorer:
    """Scores action prompts with a (possibly LoRA-wrapped) Hugging Face model."""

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
        self.model = model
        self.processor = processor
        self.tokenizer = getattr(processor, "tokenizer", processor)
        self.family = family
        self.prompts = prompts
        self.mode = mode
        self.action_norm = action_norm
        self.value_input = value_input
        #: The image inputs of a family that cross-attends to the image, else None.
        self.cross_attention = (CrossAttentionImage(self.hf_model, processor)
                                if family.cross_attends_image else None)
        if mode == "prefix":
            _check_prefix_attention(self._text_config())
        #: Set when the layers below the adapters are frozen and ``keep_lower`` asks to
        #: keep their output per state (prefix scoring only; see :meth:`_score_prefix`).
        self.frozen_lower: Any = None
        if keep_lower and mode == "prefix":
            from vlmagent.models.layers import FrozenLowerLayers, adapter_start, decoder_layers

            layers = decoder_layers(self.hf_model)
            start = adapter_start(self.hf_model, layers)
            if start > 0:
                self.frozen_lower = FrozenLowerLayers(self.hf_model, layers, start)

    # ----------------------------------------------------------------- model parts
    @property
    def hf_model(self) -> Any:
        """The transformers model under any peft wrapper (LoRA layers are inside it)."""
        m = self.model
        return m.get_base_model() if hasattr(m, "get_base_model") else m

    def _decoder(self) -> Any:
        hf = self.hf_model
        return getattr(hf, hf.base_model_prefix)

    def _lm_head(self) -> Any:
        return self.hf_model.get_output_embeddings()

    @property
    def hidden_size(self) -> int:
        from vlmagent.models.families import text_hidden_size

        return text_hidden_size(self.hf_model.config)

    @property
    def value_size(self) -> int:
        """Width of the value head's input (see ``VALUE_INPUTS``)."""
        return value_input_size(self.hidden_size, self.value_input)

    @property
    def _dtype(self) -> torch.dtype:
        return self._lm_head().weight.dtype if self._lm_head().weight.is_floating_point() \
            else torch.float32

    @property
    def _device(self) -> torch.device:
        return self._lm_head().weight.device

    # ----------------------------------------------------------------- encoding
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

    # ----------------------------------------------------------------- forward parts
    def _model_images(self, images: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Image inputs as the model's forward takes them, on its device."""
        out = {k: v.to(self._device) for k, v in images.items()}
        if self.family.flat_pixel_values:
            out["pixel_values"] = out["pixel_values"].flatten(0, 1)  # (B * P, D)
        return out

    def _image_token_id(self) -> int:
        cfg = self.hf_model.config
        return int(cfg.image_token_id)

    def _run(self, ids: torch.Tensor, mask: Any, pos: torch.Tensor | None,
             extra: dict[str, Any]) -> Any:
        return self._decoder()(
            input_ids=ids, attention_mask=mask, position_ids=pos, use_cache=False, **extra,
        )

    def _finish(self, lp_sum: torch.Tensor, enc: EncodedStates, value_h: torch.Tensor
                ) -> ScoreOutput:
        n_tok = torch.tensor([[e - s for s, e in zip(rs, re_, strict=True)]
                              for rs, re_ in zip(enc.act_start, enc.act_end, strict=True)],
                             device=lp_sum.device)
        if self.action_norm == "token":
            lp_sum = lp_sum / n_tok
        elif self.action_norm == "word":
            lp_sum = lp_sum / torch.tensor(enc.n_words, device=lp_sum.device)
        return ScoreOutput(lp_sum, value_h.float(), n_tok)

    def _token_logprobs(self, hidden: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """log P(target | hidden) for N rows: lm_head on only these rows. (N,)

        The logits are computed in fp32 (at least) from the model-dtype hidden states and
        weights (:func:`head_logits`): in bf16, ``lm_head`` in the model dtype rounds each
        logit to bf16 (spacing 0.06-0.125 at |logit| 8-32) before the log-softmax. The
        log-softmax runs in float64: in fp32 its rounding alone makes the two paths
        differ by ~1e-5 on a 10-token action; the rows are few, so it costs little.
        """
        logits = head_logits(self._lm_head(), hidden).double()  # (N, V)
        return logits.log_softmax(-1).gather(-1, targets[:, None]).squeeze(-1)

    # ----------------------------------------------------------------- scoring
    def score_encoded(self, enc: EncodedStates) -> ScoreOutput:
        """Scores of already encoded states (grad mode is the caller's)."""
        if self.mode == "prefix":
            return self._score_prefix(enc)
        return self._score_full(enc)

    def score(self, images: Any, texts: Sequence[str], actions: Sequence[str]) -> ScoreOutput:
        """Encode and score: ``images`` (B, H, W, 3) uint8 (ignored without images)."""
        return self.score_encoded(self.encode(images, texts, actions))

    def _score_full(self, enc: EncodedStates) -> ScoreOutput:
        dev = self._device
        rows, values, choices = [], [], []
        for b in range(enc.batch_size):
            row = []
            for a in range(enc.num_actions):
                seq = enc.seqs[b][a]
                ids = torch.tensor([seq], device=dev)  # (1, T)
                mask = torch.ones_like(ids)
                pos = torch.arange(len(seq), device=dev)[None]
                extra = self._extra_single(enc, b, a)
                if self.family.token_type_key and enc.image_inputs is not None:
                    # As the processor's: the model derives M-RoPE positions (Qwen-VL) or
                    # the bidirectional image mask (Gemma 3) from them.
                    extra[self.family.token_type_key] = (ids == self._image_token_id()).long()
                    if self.family.mrope:
                        pos = None  # the model's own get_rope_index
                hidden = self._run(ids, mask, pos, extra).last_hidden_state[0]  # (T, H)
                s, e = enc.act_start[b][a], enc.act_end[b][a]
                row.append(self._token_logprobs(hidden[s - 1:e - 1], ids[0, s:e]).sum())
                if a == 0:
                    values.append(_value_features(hidden[None], [enc.value_pos[b]],
                                                  self.value_input)[0])
                    choices.append(hidden[shared_prefix_length(enc, b) - 1])
            rows.append(torch.stack(row))
        out = self._finish(torch.stack(rows), enc, torch.stack(values))
        out.choice_hidden = torch.stack(choices).float()
        return out

    def _extra_single(self, enc: EncodedStates, b: int, a: int) -> dict[str, Any]:
        if self.cross_attention is not None:
            return self.cross_attention.prompt_inputs(enc, b, a, self._dtype, self._device)
        if enc.image_inputs is None:
            return {}
        return self._model_images({k: v[b:b + 1] for k, v in enc.image_inputs.items()})

    def _score_prefix(self, enc: EncodedStates) -> ScoreOutput:
        hidden, packed, lower = self._prefix_hidden(enc)
        dev = self._device
        value_h = _value_features(hidden, enc.value_pos, self.value_input)  # (B, H) or (B, 2H)
        tb, tsrc, tp, trow = packed.targets.to(dev)  # (4, N): one copy
        lp = self._token_logprobs(hidden[tb, tsrc], packed.ids.to(dev)[tb, tp])  # (N,)
        b_count, a_count = enc.batch_size, enc.num_actions
        sums = torch.zeros(b_count * a_count, device=dev, dtype=lp.dtype).index_add(0, trow, lp)
        out = self._finish(sums.view(b_count, a_count), enc, value_h)
        out.lower = lower
        last = torch.tensor([p - 1 for p in packed.plen], device=dev)
        out.choice_hidden = hidden[torch.arange(b_count, device=dev), last].float()
        return out

    def _prefix_hidden(self, enc: EncodedStates) -> tuple[torch.Tensor, _Packed,
                                                          list[LowerState] | None]:
        """The last hidden states (B, L, H) of ``enc``'s packed rows, the rows, and the
        states' :class:`LowerState` (when the layers below the adapters are frozen)."""
        # Also when ``mode`` was switched after __init__.
        _check_prefix_attention(self._text_config())
        dev = self._device
        packed = self._pack(enc)
        mask = self._packed_mask(packed)
        lower = None
        if self.frozen_lower is None:
            extra = self._prefix_extras(enc, packed)
            hidden = self._run(packed.ids.to(dev), mask, packed.rope_pos.to(dev),
                               extra).last_hidden_state
        else:
            # The layers below the adapters are frozen: their output for each state is
            # computed once (kept with its encoding) and the forward starts above them.
            lower = self._lower_states(enc, packed, mask)
            start = torch.zeros(packed.ids.shape[0], packed.ids.shape[1],
                                lower[0].hidden.shape[-1], dtype=self._dtype, device=dev)
            for b, st in enumerate(lower):
                start[b, :st.hidden.shape[0]] = st.hidden.to(dev)
            feats = None
            if self.cross_attention is not None and enc.image_inputs is not None:
                feats = torch.stack([st.image_features for st in lower]).to(dev, self._dtype)
            extra = self._prefix_extras(enc, packed, image_features=feats)
            with self.frozen_lower.replay(start):
                hidden = self._run(packed.ids.to(dev), mask, packed.rope_pos.to(dev),
                                   extra).last_hidden_state
        return hidden, packed, lower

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
        hidden, packed, lower = self._prefix_hidden(enc)
        dev = self._device
        value_h = _value_features(hidden, enc.value_pos, self.value_input)
        tb, tsrc, tp, trow = packed.targets.to(dev)
        logits = head_logits(self._lm_head(), hidden[tb, tsrc]).float()  # (N, V)
        logp = warp(logits)
        lp = logp.gather(-1, packed.ids.to(dev)[tb, tp][:, None]).squeeze(-1)  # (N,)
        # Tokens the warp removed (-inf) add nothing, and no NaN gradient either.
        finite = torch.where(torch.isfinite(logp), logp, torch.zeros((), device=dev))
        entropy = -(logp.exp() * finite).sum(-1)
        sums = torch.zeros(enc.batch_size, device=dev, dtype=lp.dtype).index_add(0, trow, lp)
        out = self._finish(sums.view(-1, 1), enc, value_h)
        out.lower = lower
        return lp, entropy, out

    def _lower_states(self, enc: EncodedStates, packed: _Packed, mask: Any
                      ) -> list[LowerState]:
        """Every state's :class:`LowerState`: those ``enc`` carries, the others computed
        by a forward of just their rows that stops below the first adapted layer."""
        known = enc.lower_states()
        missing = [b for b, st in enumerate(known) if st is None]
        if not missing:
            return known  # type: ignore[return-value]
        sub = enc if len(missing) == enc.batch_size else merge_encoded(
            [enc.select(b) for b in missing])
        sub_packed = packed if sub is enc else self._pack(sub)
        sub_mask = mask if sub is enc else self._packed_mask(sub_packed)
        dev = self._device
        with torch.no_grad(), self.frozen_lower.capture_only() as kept:
            extra = self._prefix_extras(sub, sub_packed)
            self._run(sub_packed.ids.to(dev), sub_mask, sub_packed.rope_pos.to(dev), extra)
        hidden = kept[0]  # (B', L', H)
        feats = None
        if self.cross_attention is not None and sub.image_inputs is not None:
            feats = self.cross_attention.kept_features(extra)  # (B', S, D)
        for j, b in enumerate(missing):
            n = len(sub_packed.rows[j])
            known[b] = LowerState(
                hidden[j, :n].to("cpu", copy=True),
                None if feats is None else feats[j].to("cpu", copy=True))
        return known  # type: ignore[return-value]

    def _pack(self, enc: EncodedStates) -> _Packed:
        """The packed rows of ``enc``: one per state, [prefix | continuation of action 0 |
        ... of action A-1 | pad]. ``segment`` is -2 on the prefix, the action's index on
        its continuation, -1 on padding; explicit positions restart at the prefix length
        for every action."""
        b_count, a_count = enc.batch_size, enc.num_actions
        plen = [shared_prefix_length(enc, b) for b in range(b_count)]
        rows = [enc.seqs[b][0][:plen[b]] + [t for a in range(a_count)
                                            for t in enc.seqs[b][a][plen[b]:]]
                for b in range(b_count)]
        lmax = max(len(r) for r in rows)
        ids = torch.full((b_count, lmax), self._pad_id(), dtype=torch.long)
        pos = torch.zeros(b_count, lmax, dtype=torch.long)
        segment = torch.full((b_count, lmax), -1, dtype=torch.long)
        tgt_b, tgt_p, tgt_src, tgt_row = [], [], [], []  # one entry per scored action token
        for b in range(b_count):
            p = plen[b]
            ids[b, :len(rows[b])] = torch.tensor(rows[b])
            pos[b, :p] = torch.arange(p)
            segment[b, :p] = -2
            o = p
            for a in range(a_count):
                n = len(enc.seqs[b][a]) - p
                pos[b, o:o + n] = p + torch.arange(n)
                segment[b, o:o + n] = a
                for k in range(enc.act_start[b][a] - p, enc.act_end[b][a] - p):
                    # Continuation token k is predicted by the prefix's last token (k == 0)
                    # or by the continuation's token k - 1.
                    tgt_b.append(b)
                    tgt_p.append(o + k)
                    tgt_src.append(o + k - 1 if k > 0 else p - 1)
                    tgt_row.append(b * a_count + a)
                o += n
        rope_pos = pos
        if self.family.mrope and enc.image_inputs is not None:
            rope_pos = self._mrope_positions(ids, pos, segment, plen, enc.image_inputs)
        targets = torch.tensor([tgt_b, tgt_src, tgt_p, tgt_row], dtype=torch.long)  # (4, N)
        return _Packed(rows, plen, ids, pos, segment, rope_pos, targets,
                       enc.image_inputs is not None)

    def _packed_mask(self, packed: _Packed) -> Any:
        """The tree-attention mask of packed rows: a token may attend to an earlier token of
        its own segment or to the prefix. The (B, L, L) mask is built where the model runs:
        only the (B, L) rows cross from the host, not B * L^2 mask entries per call."""
        dev = self._device
        lmax = packed.ids.shape[1]
        ids_d, seg_d = packed.ids.to(dev), packed.segment.to(dev)
        query, key = seg_d[:, :, None], seg_d[:, None, :]
        causal = torch.ones(lmax, lmax, dtype=torch.bool, device=dev).tril()
        sees_prefix = (key == -2) & (query != -1)
        same_action = (key == query) & (query >= 0)
        allowed = causal & (sees_prefix | same_action)  # (B, L, L)
        if self.family.bidirectional_image and packed.has_images:
            allowed |= _same_image(ids_d, self._image_token_id())
        allowed |= torch.eye(lmax, dtype=torch.bool, device=dev)  # padding sees itself (no NaN)
        return _layer_masks(allowed, packed.pos.to(dev), self._text_config(), self._dtype, dev)

    def _mrope_positions(self, ids: torch.Tensor, pos: torch.Tensor, segment: torch.Tensor,
                         plen: list[int], images: dict[str, torch.Tensor]) -> torch.Tensor:
        """(3, B, L) M-RoPE positions of the packed rows.

        The prefix (which holds the image) gets the model's own ``get_rope_index``; each
        continuation token k gets ``max(prefix positions) + 1 + k`` in all three
        components, which is what ``get_rope_index`` gives the same token in the action's
        full prompt (text after an image continues at its maximum + 1). Padding: 0.
        """
        b_count, pmax = ids.shape[0], max(plen)
        prefix = ids[:, :pmax]
        in_prefix = (torch.arange(pmax)[None, :] < torch.tensor(plen)[:, None]).long()  # (B, P)
        types = (prefix == self._image_token_id()).long() * in_prefix
        rope, _ = self._decoder().get_rope_index(
            prefix, mm_token_type_ids=types, image_grid_thw=images["image_grid_thw"],
            attention_mask=in_prefix,
        )  # (3, B, P)
        rope = rope.to(pos.device)
        out = torch.zeros(3, b_count, ids.shape[1], dtype=torch.long)
        for b in range(b_count):
            p = plen[b]
            out[:, b, :p] = rope[:, b, :p]
            cont = segment[b] >= 0
            # pos is p + k on continuation token k.
            out[:, b, cont] = (pos[b, cont] - p + rope[:, b, :p].max() + 1)[None]
        return out

    def _prefix_extras(self, enc: EncodedStates, packed: _Packed,
                       image_features: torch.Tensor | None = None) -> dict[str, Any]:
        """The packed rows' image inputs (a cross-attending family: ``image_features``, kept
        with the states, or computed, and the per-token image mask)."""
        if self.cross_attention is not None:
            return self.cross_attention.packed_inputs(enc, packed, self._dtype, self._device,
                                                      image_features)
        if enc.image_inputs is None:
            return {}
        return self._model_images(enc.image_inputs)

    def _text_config(self) -> Any:
        cfg = self.hf_model.config
        from vlmagent.models.families import text_config

        return text_config(cfg)

    def _pad_id(self) -> int:
        pid = self.tokenizer.pad_token_id
        return int(pid if pid is not None else (self.tokenizer.eos_token_id or 0))
