"""Model families vlmagent knows how to prompt, score and put LoRA on.

A family is found from the checkpoint's ``config.json`` ``model_type``, never from the
repository name. What differs between families and matters to us is small: whether
it sees images, how an image appears in a prompt string (one placeholder the
processor expands, or Idefics v1's ``<fake_token_around_image><image>...`` which we
write ourselves), where its language model lives (for the LoRA preset ``language``),
and what the packed prefix scoring must reproduce of the model's own forward: Qwen-VL's
multimodal RoPE (3-D position ids), Gemma 3's bidirectional attention inside an image.
Everything else goes through the Auto classes.

Gemma 3 and final-logit soft-capping: ``Gemma3ForConditionalGeneration`` in the pinned
transformers (5.27) computes ``logits = lm_head(hidden)`` without applying
``text_config.final_logit_softcapping`` (only the text-only ``Gemma3ForCausalLM`` does),
and the published Gemma 3 configs set it to null. Scoring uses ``lm_head`` on the
decoder's hidden states, which is what that model does; the tiny Gemma 3 sets a small
cap on purpose, so the teacher-forced test fails if a transformers upgrade starts
applying it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from vlmagent.errors import VlmAgentError


@dataclass(frozen=True)
class Family:
    """What vlmagent needs to know about one model family."""

    #: Short name used in messages, checkpoints and ``--dry-run`` output.
    name: str
    #: ``config.model_type`` values that belong to the family.
    model_types: tuple[str, ...]
    #: Vision-language model (else a text-only causal LM that gets the description only).
    is_vlm: bool
    #: peft regex for the preset ``--lora-targets language``: q/k/v of the language
    #: model's self-attention only (not the vision tower, resampler or cross-attention).
    language_regex: str
    #: Text that stands for the image in a prompt string.
    image_text: str = "<image>"
    #: True when the processor turns ``image_text`` into the image tokens itself; False
    #: for Idefics v1, whose processor takes interleaved lists instead, so vlmagent
    #: tokenizes the prompt string itself and builds the image inputs (which it knows how
    #: to do for a family that ``cross_attends_image`` only).
    processor_expands_image: bool = True
    #: The image enters through gated cross-attention (Idefics v1): vlmagent runs the
    #: vision tower (and resampler) itself, once per state, passes the features to the
    #: forward, and gives every token a mask saying whether it may attend to the image
    #: (:mod:`vlmagent.models.cross_attention`). Its config says the rest, as Idefics v1's
    #: does: a gated cross-attention block before every ``cross_layer_interval``-th
    #: decoder layer, and a perceiver resampler (``perceiver_config``) after the vision
    #: tower when ``use_resampler``; the text holds one token per image, the model reads
    #: the resampler's latents (else the tower's sequence).
    cross_attends_image: bool = False
    #: The vocabulary has ``config.additional_vocab_size`` tokens beyond ``vocab_size``
    #: (Idefics v1's decoupled embeddings: the output head gives their logits too, from a
    #: second linear map, ``IdeficsDecoupledLinear.additional_fc``).
    additional_vocab: bool = False
    #: Multimodal RoPE (Qwen2-VL, Qwen2.5-VL, Qwen3-VL): text positions are 3-D (temporal,
    #: height, width) from the model's ``get_rope_index``; an image of h x w merged
    #: patches advances them by max(h, w), not by its token count.
    mrope: bool = False
    #: Image tokens attend to every token of their own image, later ones included
    #: (Gemma 3); the packed tree mask keeps that.
    bidirectional_image: bool = False
    #: The forward keyword that carries per-token modality types (1 on image tokens),
    #: from which the model derives its default positions or masks:
    #: ``mm_token_type_ids`` (Qwen-VL: M-RoPE positions) or ``token_type_ids`` (Gemma 3:
    #: bidirectional image attention). None: the model needs none.
    token_type_key: str | None = None
    #: The processor returns ``pixel_values`` as every image's patches concatenated,
    #: ``(sum of patches, D)``, with ``image_grid_thw`` giving each image's grid (Qwen-VL).
    #: vlmagent keeps them as ``(states, patches, D)`` so that states slice and stack as
    #: for the other families, and flattens them again for the forward.
    flat_pixel_values: bool = False
    #: The processor class cannot be built here without torchvision (Qwen-VL's checks
    #: its video processor): :mod:`vlmagent.models.processors` has a stand-in that does
    #: the same for images, used when ``AutoProcessor`` fails.
    needs_processor_fallback: bool = False

    def __post_init__(self) -> None:
        if not self.processor_expands_image and not self.cross_attends_image:
            raise ValueError(f"family {self.name!r}: vlmagent builds image inputs itself only "
                             "for a family that cross-attends to the image")


_QKV = r"(q_proj|k_proj|v_proj)"

FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family(
            "idefics",
            ("idefics",),
            True,
            rf"model\.layers\.\d+\.self_attn\.{_QKV}",
            image_text="<fake_token_around_image><image><fake_token_around_image>",
            processor_expands_image=False,
            cross_attends_image=True,
            additional_vocab=True,
        ),
        Family("idefics2", ("idefics2",), True, rf".*text_model.*\.{_QKV}"),
        Family("idefics3", ("idefics3",), True, rf".*text_model.*\.{_QKV}"),
        Family("smolvlm", ("smolvlm",), True, rf".*text_model.*\.{_QKV}"),
        Family("llava", ("llava",), True, rf".*language_model.*\.{_QKV}"),
        *(
            Family(
                name,
                (name,),
                True,
                # The vision tower's attention is one fused ``qkv``: only the LM matches.
                rf".*language_model.*\.{_QKV}",
                image_text="<|vision_start|><|image_pad|><|vision_end|>",
                mrope=True,
                token_type_key="mm_token_type_ids",
                flat_pixel_values=True,
                needs_processor_fallback=True,
            )
            for name in ("qwen2_vl", "qwen2_5_vl", "qwen3_vl")
        ),
        Family(
            "gemma3",
            ("gemma3",),
            True,
            # Not the SigLIP tower's ``vision_tower...self_attn.q_proj``.
            rf".*language_model.*\.{_QKV}",
            image_text="<start_of_image>",
            bidirectional_image=True,
            token_type_key="token_type_ids",
        ),
        # Llama-style decoder-only LMs: same module names, lm_head without soft-capping.
        Family("llama", ("llama", "mistral", "qwen2", "qwen3"), False, rf".*\.{_QKV}"),
    )
}


def supported_model_types() -> list[str]:
    """Every ``config.model_type`` vlmagent accepts."""
    return [t for f in FAMILIES.values() for t in f.model_types]


def family_for_model_type(model_type: str | None) -> Family:
    """The family of a ``config.model_type``; a one-line :class:`VlmAgentError` if unknown."""
    for fam in FAMILIES.values():
        if model_type in fam.model_types:
            return fam
    raise VlmAgentError(
        f"unsupported model family {model_type!r}; supported: "
        + ", ".join(f"{f.name} ({'/'.join(f.model_types)})" for f in FAMILIES.values())
    )


def get_family(name: str) -> Family:
    """A family by its short name (as stored in checkpoints)."""
    if name not in FAMILIES:
        return family_for_model_type(name)
    return FAMILIES[name]


def text_config(config: Any) -> Any:
    """The language model's config of a (vision-)language model config (itself for a
    text-only model or one without sub-configs, such as Idefics v1)."""
    return config.get_text_config() if hasattr(config, "get_text_config") else config


def text_hidden_size(config: Any) -> int:
    """The language model's hidden size: the value head's input width (per token)."""
    return int(text_config(config).hidden_size)
