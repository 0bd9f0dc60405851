"""LoRA adapters (peft): the only module of vlmagent that imports peft.

Defaults are the paper's: r=64, alpha=16, dropout 0, targets ``q_proj``/``k_proj``/
``v_proj`` in EVERY module (language model, vision tower, perceiver resampler and
Idefics' gated cross-attention alike: for Idefics-9B that is 79,003,648 parameters).
``--lora-targets`` takes comma-separated module names, a regex (peft full-matches
it against module paths), or the preset ``language``: q/k/v of the language model's
self-attention only (the family's regex in :mod:`vlmagent.models.families`).
``--lora-layers K`` keeps, of those, the ones in the top K decoder layers: everything
below is frozen, so the scorer can keep its output (:mod:`vlmagent.models.layers`).

peft keeps adapter weights in fp32 even on a bf16 or 4-bit base
(``autocast_adapter_dtype``), which :func:`vlmagent.models.quant.weight_bytes` callers
count at 4 bytes a parameter.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from torch import nn

from vlmagent.errors import VlmAgentError
from vlmagent.models.families import Family

DEFAULT_TARGETS = "q_proj,k_proj,v_proj"
ADAPTER_FILES = ("adapter_config.json", "adapter_model.safetensors")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def resolve_targets(targets: str | Sequence[str] | None, family: Family) -> list[str] | str:
    """peft ``target_modules`` for a ``--lora-targets`` value.

    ``None``/``"default"`` -> the paper's q/k/v names; ``"language"`` -> the family's
    regex; ``"a,b"`` -> names; anything else -> a regex (validated here).
    """
    if targets is None or targets == "default":
        targets = DEFAULT_TARGETS
    if not isinstance(targets, str):
        names = [str(t) for t in targets]
        if not names:
            raise VlmAgentError("--lora-targets is empty")
        return names
    text = targets.strip()
    if text == "language":
        return family.language_regex
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if parts and all(_NAME.match(p) for p in parts):
        return parts
    try:
        re.compile(text)
    except re.error as err:
        raise VlmAgentError(f"--lora-targets {text!r} is neither module names nor a regex: "
                            f"{err}") from err
    return text


def top_layer_targets(model: nn.Module, targets: list[str] | str, layers: int) -> list[str]:
    """The full module paths that ``targets`` (peft's names or regex) select AND that sit in
    the top ``layers`` decoder layers of the language model (for Idefics v1 also the
    cross-attention blocks before them); never the vision tower or a resampler."""
    from vlmagent.models.layers import decoder_layers

    dec = decoder_layers(model)
    if layers > dec.count:
        raise VlmAgentError(f"--lora-layers {layers}: the language model has {dec.count} "
                            f"decoder layers; use 1 to {dec.count}, or 0 for all of them")
    first = dec.count - layers

    def selected(name: str) -> bool:
        if isinstance(targets, str):
            return re.fullmatch(targets, name) is not None
        return any(name == t or name.endswith("." + t) for t in targets)

    names = [n for n, m in model.named_modules()
             if isinstance(m, nn.Linear) and selected(n)
             and (dec.layer_of(n) is not None and dec.layer_of(n) >= first)]
    if not names:
        raise VlmAgentError(f"--lora-targets matched no module in the top {layers} decoder "
                            "layers")
    return names


def apply_lora(
    model: nn.Module,
    family: Family,
    *,
    r: int = 64,
    alpha: float = 16,
    dropout: float = 0.0,
    targets: str | Sequence[str] | None = None,
    layers: int = 0,
) -> Any:
    """Wrap a frozen base model in a peft ``PeftModel`` with fresh LoRA adapters; with
    ``layers`` > 0 only on the targets inside the top ``layers`` decoder layers
    (:func:`top_layer_targets`)."""
    from peft import LoraConfig, get_peft_model

    if r <= 0:
        raise VlmAgentError(f"--lora-r must be positive, got {r}")
    if layers < 0:
        raise VlmAgentError(f"--lora-layers must not be negative, got {layers}")
    target_modules = resolve_targets(targets, family)
    if layers:
        target_modules = top_layer_targets(model, target_modules, layers)
    config = LoraConfig(
        r=r, lora_alpha=alpha, lora_dropout=dropout, target_modules=target_modules,
        bias="none",
    )
    try:
        peft_model = get_peft_model(model, config)
    except ValueError as err:
        # peft: "Target modules ... not found in the base model".
        raise VlmAgentError(f"--lora-targets matched nothing usable: "
                            f"{str(err).splitlines()[0]}") from err
    return peft_model


def lora_parameters(peft_model: nn.Module) -> list[nn.Parameter]:
    """The adapter parameters (what the policy optimizer group trains)."""
    return [p for n, p in peft_model.named_parameters() if "lora_" in n]


def count_lora_parameters(peft_model: nn.Module) -> int:
    return sum(p.numel() for p in lora_parameters(peft_model))


def save_adapter(peft_model: Any, directory: Path) -> None:
    """Write ``adapter_config.json`` + ``adapter_model.safetensors`` (peft's own format,
    loadable with ``PeftModel.from_pretrained(base, directory)``)."""
    peft_model.save_pretrained(str(directory))


def load_adapter(peft_model: Any, directory: Path) -> None:
    """Load adapter weights written by :func:`save_adapter` into ``peft_model``."""
    from peft import set_peft_model_state_dict
    from safetensors.torch import load_file

    path = Path(directory) / "adapter_model.safetensors"
    if not path.is_file():
        raise VlmAgentError(f"no LoRA adapter in {directory} (adapter_model.safetensors missing)")
    state = load_file(str(path), device=str(next(peft_model.parameters()).device))
    result = set_peft_model_state_dict(peft_model, state)
    missing = [k for k in getattr(result, "missing_keys", []) if "lora_" in k]
    unexpected = list(getattr(result, "unexpected_keys", []))
    if missing or unexpected:
        raise VlmAgentError(
            f"the adapter in {directory} does not fit this model "
            f"({len(missing)} missing, {len(unexpected)} unexpected LoRA tensors): "
            "different --lora-targets/--lora-r or another base model?"
        )
