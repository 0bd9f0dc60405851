"""Device, dtype and quantization choices, and what the weights will cost in memory.

``auto`` means: bf16 weights and the paper's 4-bit NF4 on CUDA; fp32 and no
quantization on CPU (bitsandbytes is smaller but not faster there, and fp32 keeps
the scoring tests exact). bitsandbytes is imported only when 4/8-bit is asked for
(its import takes seconds).

4-bit on CPU has a trap (see shared/PLATFORM.md): after an eval-mode no-grad forward,
``Linear4bit`` switches to a packed CPU kernel without autograd and every later LoRA
gradient is silently zero. :func:`defuse_cpu_4bit` turns that kernel off on every
4-bit layer; :func:`vlmagent.models.loading.load_model` calls it for CPU 4-bit loads.
"""

from __future__ import annotations

import os
from typing import Any

import torch

from vlmagent.errors import VlmAgentError

DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16, "fp32": torch.float32}
QUANTIZE_CHOICES = ("auto", "4bit", "8bit", "none")
#: Kept in full precision under 4/8-bit: the paper quantizes everything but these.
SKIP_QUANTIZE = ["lm_head", "embed_tokens"]


def resolve_device(device: str = "auto") -> torch.device:
    """``auto`` -> CUDA when available, else CPU; ``cuda`` -> this process's GPU.

    Under ``accelerate launch`` / ``torchrun`` each process owns GPU ``LOCAL_RANK``, so
    ``auto`` and ``cuda`` mean ``cuda:LOCAL_RANK`` there (a 4-bit model cannot be moved
    after loading: it must be loaded onto the right GPU). ``cuda:N`` is taken as given.
    """
    if device in (None, "auto"):
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device not in ("cpu", "cuda") and not str(device).startswith("cuda:"):
        raise VlmAgentError(f"unknown device {device!r}; choose auto, cpu or cuda")
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise VlmAgentError("--device cuda was asked for but no CUDA GPU is available")
    if device == "cuda":
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        count = torch.cuda.device_count()
        if local_rank >= count:
            raise VlmAgentError(
                f"process LOCAL_RANK={local_rank} has no GPU of its own ({count} visible)"
            )
        device = f"cuda:{local_rank}"
    return torch.device(device)


def resolve_dtype(dtype: str | torch.dtype = "auto", device: torch.device | None = None
                  ) -> torch.dtype:
    """``auto`` -> bf16 on CUDA, fp32 on CPU."""
    if isinstance(dtype, torch.dtype):
        return dtype
    if dtype in (None, "auto"):
        dev = device if device is not None else resolve_device("auto")
        return torch.bfloat16 if dev.type == "cuda" else torch.float32
    if dtype not in DTYPES:
        raise VlmAgentError(f"unknown dtype {dtype!r}; choose auto, {', '.join(DTYPES)}")
    return DTYPES[dtype]


def resolve_quantize(quantize: str = "auto", device: torch.device | None = None) -> str:
    """``auto`` -> ``4bit`` on CUDA, ``none`` on CPU."""
    if quantize not in QUANTIZE_CHOICES:
        raise VlmAgentError(
            f"unknown quantization {quantize!r}; choose {', '.join(QUANTIZE_CHOICES)}"
        )
    if quantize == "auto":
        dev = device if device is not None else resolve_device("auto")
        return "4bit" if dev.type == "cuda" else "none"
    return quantize


def quantization_config(quantize: str) -> Any:
    """A ``BitsAndBytesConfig`` for ``4bit``/``8bit`` (None for ``none``).

    4bit is the paper's: NF4, double quantization, bf16 compute; lm_head and the token
    embeddings stay unquantized.
    """
    if quantize == "none":
        return None
    from transformers import BitsAndBytesConfig

    if quantize == "4bit":
        return BitsAndBytesConfig(
            load_in_4bit=True,
            bnb_4bit_quant_type="nf4",
            bnb_4bit_use_double_quant=True,
            bnb_4bit_compute_dtype=torch.bfloat16,
            llm_int8_skip_modules=list(SKIP_QUANTIZE),
        )
    if quantize == "8bit":
        return BitsAndBytesConfig(load_in_8bit=True, llm_int8_skip_modules=list(SKIP_QUANTIZE))
    raise VlmAgentError(f"unknown quantization {quantize!r}")


def defuse_cpu_4bit(model: torch.nn.Module) -> int:
    """Disable bitsandbytes' packed CPU 4-bit kernel (no autograd) on every layer.

    Returns the number of 4-bit layers touched. Without this, the first no-grad
    forward in eval mode (a rollout) makes all later LoRA gradients exactly zero.
    """
    n = 0
    for module in model.modules():
        if type(module).__name__ == "Linear4bit" and hasattr(module, "support_avx512bf16_for_cpu"):
            module.support_avx512bf16_for_cpu = False
            n += 1
    return n


def _quantized(name: str, module: torch.nn.Module) -> bool:
    # transformers' bitsandbytes integration swaps every nn.Linear not named in the
    # skip list; Conv patch embeddings, norms and embeddings stay as they are.
    return isinstance(module, torch.nn.Linear) and not any(
        s in name.split(".") for s in SKIP_QUANTIZE
    )


def weight_bytes(model: torch.nn.Module, quantize: str, dtype: torch.dtype) -> int:
    """Bytes the weights take once loaded at ``quantize`` (works on a meta-device model).

    4bit: NF4 packs 2 weights a byte plus one 8-bit absmax per 64-weight block and, with
    double quantization, one fp32 constant per 256 blocks. 8bit: 1 byte a weight plus
    one fp32 scale per output row. Everything not quantized is counted at ``dtype``.
    Buffers (rotary tables, position ids) are left out: they are not weights.
    """
    elem = torch.empty((), dtype=dtype).element_size()
    total = 0.0
    seen: set[int] = set()
    for name, module in model.named_modules():
        for pname, p in module.named_parameters(recurse=False):
            if id(p) in seen:
                continue
            seen.add(id(p))
            if quantize != "none" and pname == "weight" and _quantized(name, module):
                n = p.numel()
                if quantize == "4bit":
                    blocks = -(-n // 64)
                    total += n / 2 + blocks + 4 * -(-blocks // 256)
                else:
                    total += n + 4 * p.shape[0]
            else:
                total += p.numel() * elem
    return int(total)
