"""Load a model + processor from a Hugging Face hub id or a local directory.

Departures from a plain ``from_pretrained``:
- The hub is checked BEFORE any heavy load, with one short request and no retries:
  offline (``HF_HUB_OFFLINE=1`` or an unreachable hub) and not in the local cache is
  a one-line :class:`VlmAgentError` within seconds instead of minutes of retries
  (huggingface_hub retries each file about 5 times with back-off).
- The family comes from ``config.model_type`` (see :mod:`vlmagent.models.families`);
  an unknown one is an error naming the supported families.
- The base model is frozen (``requires_grad_(False)``): only LoRA and the value head
  train. 4-bit on CPU gets the packed-kernel trap defused (see :mod:`.quant`).
"""

from __future__ import annotations

import os
import re
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlmagent.errors import VlmAgentError
from vlmagent.models.families import Family, family_for_model_type
from vlmagent.models.quant import (
    defuse_cpu_4bit,
    quantization_config,
    resolve_device,
    resolve_dtype,
    resolve_quantize,
)

#: Seconds the one hub probe may take before the hub counts as unreachable.
HUB_PROBE_TIMEOUT_S = 5.0
_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.\-]*(/[\w.\-]+)?$")


@dataclass
class LoadedModel:
    """A loaded, frozen base model and what was decided while loading it."""

    model: Any
    #: A processor for VLMs, a tokenizer for text-only LMs.
    processor: Any
    family: Family
    device: Any
    dtype: Any
    #: The directory or hub id the weights came from.
    source: str
    quantize: str = "none"

    @property
    def is_vlm(self) -> bool:
        return self.family.is_vlm

    @property
    def tokenizer(self) -> Any:
        return getattr(self.processor, "tokenizer", self.processor)


#: Models shipped inside the package, by ``--model`` name (also the default model).
BUNDLED_MODELS = {"tiny": "vlmagent-tiny"}
DEFAULT_BUNDLED = "tiny"


def bundled_model_dir(name: str = DEFAULT_BUNDLED) -> Path:
    """Where a bundled model lives inside the installed package."""
    return Path(__file__).resolve().parent.parent / "assets" / BUNDLED_MODELS[name]


def resolve_model_path(model: str | os.PathLike | None) -> str:
    """The directory or hub id behind a ``--model`` value.

    ``None``, ``""`` and ``"tiny"`` are the bundled ``vlmagent-tiny``; otherwise a name is a
    local directory when one exists, else a hub id.
    """
    if model is None or str(model).strip() in ("", *BUNDLED_MODELS):
        name = DEFAULT_BUNDLED if model is None or not str(model).strip() else str(model).strip()
        path = bundled_model_dir(name)
        if not (path / "config.json").is_file():
            raise VlmAgentError(
                f"the bundled model {BUNDLED_MODELS[name]} is missing from this installation "
                f"({path}); reinstall vlmagent or pass --model"
            )
        return str(path)
    text = os.path.expanduser(str(model))
    if Path(text).is_dir():
        if not (Path(text) / "config.json").is_file():
            raise VlmAgentError(f"model directory {text} has no config.json")
        return str(Path(text).resolve())
    # A hub id is "name" or "owner/name"; anything else path-like is a missing dir.
    if text.startswith((".", "/", "~")) or text.count("/") > 1 or Path(text).exists():
        raise VlmAgentError(f"model directory {text} does not exist")
    if not _REPO_ID.match(text):
        raise VlmAgentError(f"{text!r} is neither a local directory nor a hub id (owner/name)")
    return text


def _hub_offline() -> bool:
    from huggingface_hub import constants

    return bool(constants.HF_HUB_OFFLINE)


def _in_cache(repo_id: str) -> bool:
    from huggingface_hub import try_to_load_from_cache

    return isinstance(try_to_load_from_cache(repo_id, "config.json"), str)


def _probe_hub(repo_id: str, timeout: float = HUB_PROBE_TIMEOUT_S) -> str:
    """``"ok"``, ``"missing"`` (404/401/403: no such repo, or gated) or ``"unreachable"``."""
    from huggingface_hub import constants

    url = f"{constants.ENDPOINT.rstrip('/')}/api/models/{repo_id}"
    headers = {}
    token = os.environ.get("HF_TOKEN")
    if token:
        headers["Authorization"] = f"Bearer {token}"
    try:
        urllib.request.urlopen(urllib.request.Request(url, method="HEAD", headers=headers),
                               timeout=timeout)
        return "ok"
    except urllib.error.HTTPError as err:
        return "missing" if err.code in (401, 403, 404) else "unreachable"
    except (urllib.error.URLError, OSError, ValueError):
        return "unreachable"


def hub_files_only(source: str) -> bool:
    """Whether ``source`` must be loaded with ``local_files_only=True``.

    Local directories: yes. Hub ids: only if offline but cached. Raises a one-line
    :class:`VlmAgentError` when a hub id can be neither downloaded nor found cached.
    """
    if Path(source).is_dir():
        return True
    if _hub_offline():
        if _in_cache(source):
            return True
        raise VlmAgentError(
            f"model {source} is not in the local cache and the hub is offline "
            "(HF_HUB_OFFLINE=1): download it first or pass a local directory"
        )
    status = _probe_hub(source)
    if status == "ok":
        return False
    if _in_cache(source):
        return True
    if status == "missing":
        raise VlmAgentError(
            f"model {source} was not found on the Hugging Face hub (or it is gated: "
            "log in first): check the id or pass a local directory"
        )
    raise VlmAgentError(
        f"cannot reach the Hugging Face hub for {source}: download it first or pass "
        "a local directory"
    )


def load_config(model: str | os.PathLike | None, *, trust_remote_code: bool = False
                ) -> tuple[Any, str, bool]:
    """``(config, source, local_files_only)`` for a ``--model`` value, without weights."""
    from transformers import AutoConfig

    source = resolve_model_path(model)
    local_only = hub_files_only(source)
    try:
        config = AutoConfig.from_pretrained(
            source, local_files_only=local_only, trust_remote_code=trust_remote_code
        )
    except ValueError as err:
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        if "trust_remote_code" in str(err):
            raise VlmAgentError(
                f"model {source} needs custom code: pass --trust-remote-code if you trust it"
            ) from err
        raise VlmAgentError(f"cannot read the config of {source}: {msg}") from err
    except OSError as err:
        raise VlmAgentError(f"cannot read the config of {source}: {str(err).splitlines()[0]}"
                            ) from err
    return config, source, local_only


class _OfflineTrustNote:
    """A logging filter that drops the ``kernels`` package's note "Skipping publisher trust
    check for '...' because Hugging Face Hub is in offline mode." (printed on every
    bitsandbytes import with ``HF_HUB_OFFLINE=1``): offline is what the user asked for and
    the note asks nothing of them. Every other record passes."""

    @staticmethod
    def filter(record: Any) -> bool:
        return not str(record.getMessage()).startswith("Skipping publisher trust check")


def quiet_libraries() -> None:
    """Silence what the libraries print on every load: transformers' progress bars and
    info lines, bitsandbytes' harmless note that an optional CPU kernel is missing
    (PLATFORM.md) and the kernels package's offline-mode note (:class:`_OfflineTrustNote`).
    Warnings that matter (errors) still show."""
    import logging

    import transformers

    transformers.utils.logging.set_verbosity_error()
    transformers.utils.logging.disable_progress_bar()
    logging.getLogger("bitsandbytes").setLevel(logging.ERROR)
    kernels_hub = logging.getLogger("kernels._internals.hf_hub")
    if not any(isinstance(f, _OfflineTrustNote) for f in kernels_hub.filters):
        kernels_hub.addFilter(_OfflineTrustNote())


def _load_processor(auto: Any, family: Family, source: str, local_only: bool,
                    trust_remote_code: bool) -> Any:
    """``AutoProcessor``, or the family's stand-in where that cannot be built here.

    The Qwen-VL processors need torchvision just to be constructed (their video
    processor); without it they raise ImportError (loading) or AttributeError
    (constructing), and :class:`vlmagent.models.processors.QwenVLImageProcessor` does the
    same for images. With torchvision the real processor is used.
    """
    try:
        return auto.from_pretrained(
            source, local_files_only=local_only, trust_remote_code=trust_remote_code
        )
    except (ImportError, AttributeError):
        if not family.needs_processor_fallback:
            raise
    from vlmagent.models.processors import QwenVLImageProcessor

    return QwenVLImageProcessor.from_pretrained(
        source, local_files_only=local_only, trust_remote_code=trust_remote_code
    )


def load_model(
    model: str | os.PathLike | None,
    *,
    dtype: str = "auto",
    device: str = "auto",
    quantize: str = "auto",
    trust_remote_code: bool = False,
) -> LoadedModel:
    """Load a frozen base model and its processor (VLM) or tokenizer (text LM)."""
    quiet_libraries()
    from transformers import (
        AutoModelForCausalLM,
        AutoModelForImageTextToText,
        AutoProcessor,
        AutoTokenizer,
    )

    config, source, local_only = load_config(model, trust_remote_code=trust_remote_code)
    family = family_for_model_type(getattr(config, "model_type", None))
    dev = resolve_device(device)
    torch_dtype = resolve_dtype(dtype, dev)
    quant = resolve_quantize(quantize, dev)
    qconfig = quantization_config(quant)

    kwargs: dict[str, Any] = dict(
        config=config,
        dtype=torch_dtype,
        local_files_only=local_only,
        trust_remote_code=trust_remote_code,
    )
    if qconfig is not None:
        kwargs["quantization_config"] = qconfig
        kwargs["device_map"] = {"": str(dev)}
    cls = AutoModelForImageTextToText if family.is_vlm else AutoModelForCausalLM
    try:
        hf_model = cls.from_pretrained(source, **kwargs)
        if family.is_vlm:
            processor = _load_processor(AutoProcessor, family, source, local_only,
                                        trust_remote_code)
        else:
            processor = AutoTokenizer.from_pretrained(
                source, local_files_only=local_only, trust_remote_code=trust_remote_code
            )
    except ImportError as err:
        raise VlmAgentError(f"cannot load {source}: {str(err).splitlines()[0]}") from err
    except OSError as err:
        raise VlmAgentError(f"cannot load {source}: {str(err).splitlines()[0]}") from err
    if qconfig is None:
        hf_model.to(dev)
    elif quant == "4bit" and dev.type == "cpu":
        defuse_cpu_4bit(hf_model)
    hf_model.requires_grad_(False)
    tok = getattr(processor, "tokenizer", processor)
    if not getattr(tok, "is_fast", False):
        raise VlmAgentError(
            f"model {source} has no fast tokenizer; scoring needs character offsets"
        )
    return LoadedModel(
        model=hf_model,
        processor=processor,
        family=family,
        device=dev,
        dtype=torch_dtype,
        source=source,
        quantize=quant,
    )


def model_fingerprint(model: str | os.PathLike | None) -> str | None:
    """Which weights a ``--model`` value loads: a local directory (or the bundled model) by
    its name and its files' names, sizes and JSON bytes (a retrained model changes it); a
    hub id by itself; None for None."""
    if model is None:
        return None
    import hashlib

    try:
        path = Path(resolve_model_path(model))
    except VlmAgentError:  # not a model folder nor a hub id: itself (loading will say why)
        return str(model)
    if not path.is_dir():  # a hub id
        return str(model)
    h = hashlib.sha256()
    for f in sorted(path.iterdir()):
        if f.is_file():
            h.update(f.name.encode())
            h.update(str(f.stat().st_size).encode())
            if f.suffix == ".json":
                h.update(f.read_bytes())
    return f"{path.name}:{h.hexdigest()[:16]}"
