"""Peak training memory of one process, estimated without loading weights (``--dry-run``).

    peak_train_bytes = weight_bytes + grad_bytes + optimizer_bytes
                       + activation_bytes + logit_bytes + logit_transient_bytes

Exact terms (given the model's config; the tests check them on tiny models):

- ``weight_bytes``: the base at its quantization (:func:`vlmagent.models.quant.weight_bytes`)
  + LoRA and value head in fp32.
- ``grad_bytes``: one fp32 gradient per trainable parameter (LoRA + value head).
- ``optimizer_bytes``: ``torch.optim.Adam``'s state: two fp32 moments per trainable
  parameter and one 4-byte ``step`` per trainable tensor.

Estimates (of what autograd keeps for backward during one minibatch's forward, the
peak of an update; the rollout runs without gradients and holds far less):

- ``activation_bytes``, per state row of ``row_tokens`` tokens (prefix scoring: the
  prefix once + every action's continuation; full scoring: one row per action), ``b``
  rows a minibatch, element size ``e`` of the compute dtype (bf16 also under 4-bit):

  * each text decoder layer, per token: ``2 * 4H`` (two RMSNorms keep an fp32 copy of
    their input) ``+ 4H * e`` (attention's q, k, v after RoPE and its output; k and v
    repeated to every head) ``+ 3I * e`` (SiLU/GELU-gated MLP: the gate's input, the
    activation and the up projection); frozen base linears, 4-bit ones included, keep
    no input (they need only their weight to pass the gradient on). Idefics v1's gated
    cross-attention layers count as decoder layers.
  * each adapted module (LoRA on a layer with ``in`` inputs, rank ``r``), per token of
    its input: ``4 * in`` (peft casts the input to the adapter's fp32; in fp32 the
    modules of one attention block share that input) ``+ 4r`` (``lora_A``'s output).
  * the vision tower, only when LoRA reaches it (otherwise nothing there needs a
    gradient): per layer and image token ``2H_v * e`` (LayerNorms) ``+ 4H_v * e``
    (attention) ``+ I_v * e`` (the MLP's activation input); Idefics v1's perceiver
    resampler likewise over its context + latents.
  * the final norm ``4H`` per token, and the packed path's additive 4D mask
    ``b * L^2 * e`` once (shared by the layers; twice with sliding-window layers).

- ``logit_bytes``: the scored rows' float64 log-softmax kept for backward: ``N * V * 8``
  for the ``N`` action tokens of a minibatch (a few per action), plus their hidden rows.
- ``logit_transient_bytes``: ``N * V * 16`` more while the head runs (the float64 logits
  and the log-softmax's gradient).

Not modelled: the CUDA context and cuBLAS workspaces (outside
``torch.cuda.max_memory_allocated``), the caching allocator's fragmentation, the
backward's working memory beyond the logits (about one layer's activations at a time),
layer norms of q/k (Qwen3, Gemma 3), Gemma 3's extra norms.

The token counts come from the model's own processor and tokenizer when they are on disk
(the env's first observation encoded exactly as scoring encodes it); from a config
alone, text is estimated at :data:`CHARS_PER_TOKEN` characters a token and image tokens
from the config (:func:`image_tokens`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

#: Characters per token of English prompt text for a subword tokenizer (LLaMA's and
#: similar BPEs give 3.5-4.5 on the environments' descriptions), when no tokenizer is
#: on disk.
CHARS_PER_TOKEN = 4.0
#: Tokens a chat template adds around the user turn and the assistant header, when no
#: tokenizer is on disk (role names, markers, newlines).
CHAT_OVERHEAD_TOKENS = 12
#: Module path parts that put a LoRA layer in the vision tower (or Idefics' resampler).
_VISION_PARTS = ("vision_model", "vision_tower", "visual", "vision_encoder")


@dataclass
class RowTokens:
    """What one state's scoring row holds, in tokens."""

    #: Tokens of the shared prefix (image tokens included).
    prefix: int
    #: Tokens of each action's continuation after the prefix.
    continuations: list[int]
    #: Action tokens scored per action (each gets a row of logits).
    scored: list[int]
    #: The vision tower's sequence length per image (patches, tiles included).
    vision_tokens: int = 0
    #: Image features each text token cross-attends to (Idefics v1), else 0.
    cross_tokens: int = 0
    #: ``tokenizer`` (exact) or ``estimate (N chars/token)``.
    source: str = field(default="tokenizer")

    @property
    def packed(self) -> int:
        """Tokens of the packed prefix row: prefix + every continuation."""
        return self.prefix + sum(self.continuations)

    @property
    def full(self) -> list[int]:
        """Tokens of each action's own prompt (the full scoring path's rows)."""
        return [self.prefix + c for c in self.continuations]


from vlmagent.models.families import get_family  # noqa: E402
from vlmagent.models.families import text_config as _text_config  # noqa: E402
from vlmagent.models.rows import shared_prefix_length  # noqa: E402


def _vision_config(config: Any) -> Any:
    return getattr(config, "vision_config", None)


def _qwen_tokens(config: Any, image_size: int) -> tuple[int, int]:
    vc = config.vision_config
    patch = int(getattr(vc, "patch_size", 14))
    merge = int(getattr(vc, "spatial_merge_size", 2))
    side = max(1, round(image_size / (patch * merge))) * merge  # patches per side
    return side * side // (merge * merge), side * side


def image_tokens(family: str, config: Any, image_size: int) -> tuple[int, int, int]:
    """(decoder tokens, vision tower tokens, cross-attention tokens) one image costs.

    From the config alone, for an env image of ``image_size`` pixels: a family that
    cross-attends to the image (Idefics v1) puts one ``<image>`` token (between two
    ``<fake_token_around_image>``) in the text and cross-attends to the perceiver's
    latents (or the vision tower's sequence without a resampler); Idefics2 puts its
    perceiver's latents in the sequence; Idefics3/SmolVLM a tile's patches after pixel
    shuffle (no image splitting); LLaVA its patches; Qwen-VL its merged patches at the env's
    image size; Gemma 3 ``mm_tokens_per_image``.
    """
    vc = _vision_config(config)
    if get_family(family).cross_attends_image:
        side = int(vc.image_size) // int(vc.patch_size)
        latents = (int(config.perceiver_config.resampler_n_latents)
                   if config.use_resampler else side * side + 1)
        return 3, side * side + 1, latents
    if family == "idefics2":
        side = int(vc.image_size) // int(vc.patch_size)
        return int(config.perceiver_config.resampler_n_latents) + 2, side * side, 0
    if family in ("idefics3", "smolvlm"):
        side = int(vc.image_size) // int(vc.patch_size)
        scale = int(getattr(config, "scale_factor", 1))
        return side * side // (scale * scale) + 3, side * side, 0
    if family == "llava":
        side = int(vc.image_size) // int(vc.patch_size)
        return int(getattr(config, "image_seq_length", side * side)), side * side + 1, 0
    if family in ("qwen2_vl", "qwen2_5_vl", "qwen3_vl"):
        merged, patches = _qwen_tokens(config, image_size)
        return merged + 2, patches, 0
    if family == "gemma3":
        side = int(vc.image_size) // int(vc.patch_size)
        return int(getattr(config, "mm_tokens_per_image", 256)) + 2, side * side, 0
    return 0, 0, 0


def estimate_row_tokens(family: str, config: Any, state_prompt: str, action_prompts: Sequence[str],
                        actions: Sequence[str], image_size: int, use_image: bool = True,
                        chars_per_token: float = CHARS_PER_TOKEN) -> RowTokens:
    """Token counts of one state's row from text lengths, without a tokenizer.

    ``state_prompt`` is the state prompt as the model reads it; ``action_prompts[a]``
    the action template filled with action ``a`` (the continuation is its action text;
    the template's shared part joins the prefix).
    """
    def tok(text: str) -> int:
        return max(1, math.ceil(len(text) / chars_per_token))

    dec, vis, cross = image_tokens(family, config, image_size) if use_image else (0, 0, 0)
    template = os.path.commonprefix(list(action_prompts))
    prefix = dec + tok(state_prompt) + tok(template) + CHAT_OVERHEAD_TOKENS
    scored = [tok(a) for a in actions]
    return RowTokens(prefix, list(scored), scored, vis if use_image else 0,
                     cross if use_image else 0, f"estimate ({chars_per_token:g} chars/token)")


def encoded_row_tokens(enc: Any, family: str, config: Any, image_size: int,
                       use_image: bool = True) -> RowTokens:
    """Exact token counts of the first state of an :class:`~vlmagent.scoring.EncodedStates`
    (the prefix as :mod:`vlmagent.scoring.packing` packs it)."""
    plen = shared_prefix_length(enc, 0)
    seqs = enc.seqs[0]
    _, vis, cross = image_tokens(family, config, image_size) if use_image else (0, 0, 0)
    return RowTokens(plen, [len(s) - plen for s in seqs],
                     [e - s for s, e in zip(enc.act_start[0], enc.act_end[0], strict=True)],
                     vis, cross, "tokenizer")


@dataclass
class LoraSite:
    """One adapted layer: where it is, its input width and rank."""

    path: str
    in_features: int
    rank: int

    @property
    def tower(self) -> str:
        """``vision`` (vision tower), ``resampler`` (Idefics' perceiver), ``cross`` (an
        Idefics gated cross-attention k/v, fed by image features) or ``text``."""
        parts = self.path.split(".")
        if "perceiver_resampler" in parts or "perceiver" in parts:
            return "resampler"
        if any(p in parts for p in _VISION_PARTS):
            return "vision"
        if "gated_cross_attn_layers" in parts and parts[-1] in ("k_proj", "v_proj"):
            return "cross"
        return "text"


def lora_sites(peft_model: Any) -> list[LoraSite]:
    """The adapted layers of a peft model (works on the meta device)."""
    sites = []
    for name, module in peft_model.named_modules():
        ranks = getattr(module, "r", None)
        if isinstance(ranks, dict) and "default" in ranks and hasattr(module, "lora_A"):
            sites.append(LoraSite(name, int(module.in_features), int(ranks["default"])))
    return sites


def _text_layer_bytes(config: Any, family: str, e: int) -> float:
    """Bytes one text token keeps for backward in one decoder layer (see the module doc)."""
    tc = _text_config(config)
    h, i = int(tc.hidden_size), int(tc.intermediate_size)
    heads = int(tc.num_attention_heads)
    return 2 * 4 * h + 4 * h * e + 3 * i * e + 4 * heads


def _text_layers(config: Any, family: str) -> int:
    tc = _text_config(config)
    n = int(tc.num_hidden_layers)
    if get_family(family).cross_attends_image:  # + the gated cross-attention blocks
        n += n // int(getattr(config, "cross_layer_interval", 1) or 1)
    return n


def _vision_bytes(config: Any, family: str, tokens: int, e: int) -> float:
    """Bytes one image keeps for backward in the vision tower (+ the perceiver resampler of a
    family that cross-attends to the image, Idefics v1)."""
    vc = _vision_config(config)
    if vc is None or tokens == 0:
        return 0.0
    h = int(getattr(vc, "embed_dim", None) or vc.hidden_size)
    i = int(getattr(vc, "intermediate_size", 4 * h))
    layers = int(getattr(vc, "num_hidden_layers", None) or getattr(vc, "depth", 0))
    total = layers * tokens * (2 * h * e + 4 * h * e + i * e)
    if get_family(family).cross_attends_image and getattr(config, "use_resampler", False):
        pc = config.perceiver_config
        ctx = tokens + int(pc.resampler_n_latents)
        total += int(pc.resampler_depth) * ctx * (2 * h * e + 4 * h * e + 4 * h * e)
    return float(total)


def _lora_bytes(sites: Sequence[LoraSite], text_tokens: int, vision_tokens: int,
                cross_tokens: int, images: int, e: int) -> float:
    """Bytes the adapters keep for backward: their (fp32) inputs and ``lora_A`` outputs."""
    per_tower = {"text": text_tokens, "cross": cross_tokens,
                 "vision": vision_tokens * images, "resampler": vision_tokens * images}
    total, shared = 0.0, set()
    for s in sites:
        tokens = per_tower[s.tower]
        total += tokens * 4 * s.rank
        key = (s.path.rsplit(".", 1)[0], s.in_features, s.tower)
        if e < 4 or key not in shared:  # fp32: one attention block's q/k/v share x
            total += tokens * 4 * s.in_features
            shared.add(key)
    return total


def activation_estimate(family: str, config: Any, rows: RowTokens, sites: Sequence[LoraSite],
                        minibatch: int, dtype_bytes: int, mode: str = "prefix",
                        sliding_window: bool = False, from_layer: int = 0) -> dict[str, int]:
    """The estimated bytes one minibatch's forward keeps for backward, by term.
    ``from_layer``: the forward starts at this decoder layer (``--lora-layers``: the
    frozen layers below are replayed from a kept hidden state and keep nothing)."""
    tc = _text_config(config)
    e = int(dtype_bytes)
    hidden, vocab = int(tc.hidden_size), int(tc.vocab_size)
    if get_family(family).additional_vocab:
        vocab += int(getattr(config, "additional_vocab_size", 0) or 0)
    lengths = [rows.packed] if mode == "prefix" else rows.full
    tokens = sum(lengths)  # text tokens of one state's rows
    images = len(lengths) if rows.vision_tokens else 0  # the full path encodes per row
    cross = rows.cross_tokens * images
    vision_adapted = any(s.tower in ("vision", "resampler") for s in sites)
    n_layers = int(tc.num_hidden_layers)
    kept = (n_layers - from_layer) / n_layers
    text = _text_layers(config, family) * kept * tokens * _text_layer_bytes(config, family, e)
    text += tokens * 4 * hidden  # final norm
    vision = _vision_bytes(config, family, rows.vision_tokens, e) * images if vision_adapted else 0
    lora = _lora_bytes(sites, tokens, rows.vision_tokens, cross, images, e)
    mask = sum(n * n for n in lengths) * e * (2 if sliding_window else 1) if mode == "prefix" \
        else 0
    scored = sum(rows.scored)
    return {
        "activation_text_bytes": int(minibatch * text),
        "activation_vision_bytes": int(minibatch * vision),
        "activation_lora_bytes": int(minibatch * lora),
        "activation_mask_bytes": int(minibatch * mask),
        "logit_bytes": int(minibatch * scored * (vocab * 8 + hidden * e)),
        "logit_transient_bytes": int(minibatch * scored * vocab * 16),
    }


def optimizer_terms(trainable_params: int, trainable_tensors: int) -> dict[str, int]:
    """fp32 gradients and Adam's two fp32 moments (+ a 4-byte step per tensor)."""
    return {"grad_bytes": 4 * trainable_params,
            "optimizer_bytes": 8 * trainable_params + 4 * trainable_tensors}


#: The estimated terms whose sum is a report's ``activation_bytes``.
ACTIVATION_KEYS = ("activation_text_bytes", "activation_vision_bytes", "activation_lora_bytes",
                   "activation_mask_bytes")


def peak_train_bytes(report: dict[str, Any]) -> int:
    """The sum of a report's memory terms (see the module docstring)."""
    keys = ("weight_bytes", "grad_bytes", "optimizer_bytes", *ACTIVATION_KEYS, "logit_bytes",
            "logit_transient_bytes")
    return int(sum(report[k] for k in keys))


def saved_for_backward(fn: Any, exclude: Any = ()) -> tuple[Any, int]:
    """Run ``fn()`` and return (its result, the bytes of the tensors autograd saved for
    backward meanwhile): each storage counted once, whole (a view keeps its base alive),
    storages of ``exclude`` (the model's parameters and buffers) left out.

    This is what :func:`activation_estimate` estimates; the tests compare the two.
    """
    import torch

    skip = {t.untyped_storage().data_ptr() for t in exclude}
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        storage = t.untyped_storage()
        ptr = storage.data_ptr()
        if ptr not in skip and t.device.type != "meta":
            seen[ptr] = max(seen.get(ptr, 0), storage.nbytes())
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    return out, sum(seen.values())
