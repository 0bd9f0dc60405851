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

import contextlib
import re
from collections.abc import Iterator, Sequence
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


def lora_parameters(peft_model: nn.Module, adapter: str | None = None) -> list[nn.Parameter]:
    """The adapter parameters (what the policy optimizer group trains): every adapter's,
    or only those of the adapter named ``adapter`` (peft's ``default``, :data:`CRITIC`)."""
    return [p for n, p in peft_model.named_parameters()
            if "lora_" in n and (adapter is None or f".{adapter}." in f"{n}.")]


#: The name of the critic's own adapter (``VLMConfig.critic = "adapter"``), beside peft's
#: ``default`` (the policy's); also the folder it is saved in.
CRITIC = "critic"


def add_critic_adapter(peft_model: Any, like: Path | None = None) -> None:
    """A second set of LoRA adapters, :data:`CRITIC`, as trainable as the policy's
    (``default``, which stays the one the forwards use): configured as the adapter saved
    in ``like`` (a shipped critic: its modules, rank and scaling; load its weights with
    :func:`load_adapter`), else as the policy's, starting at zero (``B = 0``)."""
    import copy

    if like is not None:
        from peft import LoraConfig

        config = LoraConfig.from_pretrained(str(like))
        config.inference_mode = False
    else:
        config = copy.deepcopy(peft_model.peft_config["default"])
    peft_model.add_adapter(CRITIC, config)
    peft_model.set_adapter("default")  # which also freezes every other adapter: undone
    for p in lora_parameters(peft_model):
        p.requires_grad_(True)


@contextlib.contextmanager
def active_adapter(peft_model: Any, name: str) -> Iterator[None]:
    """The forwards inside use adapter ``name`` (the others are skipped); which
    parameters train is left as it was (peft's ``set_adapter`` would freeze the others)."""
    params = lora_parameters(peft_model)
    grads = [p.requires_grad for p in params]
    before = peft_model.active_adapter
    peft_model.set_adapter(name)
    for p, g in zip(params, grads, strict=True):
        p.requires_grad_(g)
    try:
        yield
    finally:
        peft_model.set_adapter(before)
        for p, g in zip(params, grads, strict=True):
            p.requires_grad_(g)


def count_lora_parameters(peft_model: nn.Module) -> int:
    return sum(p.numel() for p in lora_parameters(peft_model))


def save_adapter(peft_model: Any, directory: Path, adapter: str = "default") -> None:
    """Write adapter ``adapter``'s ``adapter_config.json`` + ``adapter_model.safetensors``
    into ``directory`` (peft's own format, loadable with ``PeftModel.from_pretrained(base,
    directory)``)."""
    if adapter == "default":
        peft_model.save_pretrained(str(directory), selected_adapters=["default"])
        return
    import tempfile

    # peft writes a non-default adapter into a subfolder named after it.
    with tempfile.TemporaryDirectory(dir=Path(directory).parent) as tmp:
        peft_model.save_pretrained(tmp, selected_adapters=[adapter])
        Path(directory).mkdir(parents=True, exist_ok=True)
        for f in (Path(tmp) / adapter).iterdir():
            f.replace(Path(directory) / f.name)


def load_adapter(peft_model: Any, directory: Path, adapter: str = "default") -> None:
    """Load adapter weights written by :func:`save_adapter` into ``peft_model``'s adapter
    ``adapter``."""
    from peft import set_peft_model_state_dict
    from safetensors.torch import load_file

    path = Path(directory) / "adapter_model.safetensors"
    if not path.is_file():
        raise VlmAgentError(f"no LoRA adapter in {directory} (adapter_model.safetensors missing)")
    try:
        state = load_file(str(path), device=str(next(peft_model.parameters()).device))
    except Exception as err:  # safetensors' own error types: a truncated or foreign file
        raise VlmAgentError(f"{path} is not a readable adapter file: "
                            f"{str(err).splitlines()[0]}") from None
    result = set_peft_model_state_dict(peft_model, state, adapter_name=adapter)
    missing = [k for k in getattr(result, "missing_keys", [])
               if "lora_" in k and f".{adapter}." in f"{k}."]  # not another adapter's
    unexpected = list(getattr(result, "unexpected_keys", []))
    if missing or unexpected:
        raise VlmAgentError(
            f"the adapter in {directory} does not fit this model "
            f"({len(missing)} missing, {len(unexpected)} unexpected LoRA tensors): "
            "different --lora-targets/--lora-r or another base model?"
        )
