"""Model families vlmagent knows how to prompt, score and put LoRA on.

A family is found from the checkpoint's ``config.json`` ``model_type``, never from the
repository name. What differs between families and matters to us is small: whether
it sees images, how an image appears in a prompt string (one placeholder the
processor expands, or Idefics v1's ``<fake_token_around_image><image>...`` which we
write ourselves), and where its language model lives (for the LoRA preset
``language``). Everything else goes through the Auto classes.
"""

from __future__ import annotations

from dataclasses import dataclass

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
    #: tokenizes the prompt string itself and builds the image inputs.
    processor_expands_image: bool = True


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
        ),
        Family("idefics2", ("idefics2",), True, rf".*text_model.*\.{_QKV}"),
        Family("idefics3", ("idefics3",), True, rf".*text_model.*\.{_QKV}"),
        Family("smolvlm", ("smolvlm",), True, rf".*text_model.*\.{_QKV}"),
        Family("llava", ("llava",), True, rf".*language_model.*\.{_QKV}"),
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
