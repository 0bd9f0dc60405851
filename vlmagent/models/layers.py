"""The language model's decoder layers: which layer a module belongs to, and running the
decoder from a hidden state kept at a layer instead of from the embeddings.

With LoRA adapters only on the top layers (``--lora-layers K``), everything below the
lowest adapted layer is frozen: its output for a state never changes during training.
:class:`FrozenLowerLayers` lets the scorer keep that output (the hidden state entering
the first adapted layer) from the rollout's forward and start the update's forward
there, so the update runs and differentiates the top layers only:

- ``capture()``: an ordinary forward; the hidden state entering layer ``start`` is kept.
- ``capture_only()``: the same, stopped right there (the layers above are not run).
- ``replay(hidden)``: the layers below ``start`` return their input untouched (no
  compute) and layer ``start`` receives ``hidden`` instead of what reached it.

The decoder's own forward still runs around the layers (embedding lookup, rotary
positions, masks: all cheap), so nothing of a family's forward is re-implemented here;
only the layers' ``forward`` is wrapped (an instance attribute, so parameter names,
peft's adapter names and saved checkpoints are untouched). Idefics v1 runs a gated
cross-attention block before every ``cross_layer_interval``-th decoder layer: the blocks
count as part of the layer they precede, and ``start`` is aligned down to a layer that
has one, so that block is the entry point.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from torch import nn

from vlmagent.errors import VlmAgentError

_INDEX = re.compile(r"\.(\d+)(?:\.|$)")


@dataclass(frozen=True)
class DecoderLayers:
    """Where the language model's layers are inside a transformers model."""

    #: Module path of the decoder layers' ``ModuleList`` (``model.layers``, ...).
    path: str
    #: Number of decoder layers.
    count: int
    #: Module path of Idefics v1's gated cross-attention blocks, or None.
    cross_path: str | None = None
    #: A cross-attention block runs before every ``cross_interval``-th layer.
    cross_interval: int = 1

    def layer_of(self, module_name: str) -> int | None:
        """The decoder layer a module path belongs to (a cross-attention block counts as
        the layer it runs before), or None when it is outside the decoder layers."""
        for prefix, scale in ((self.path, 1), (self.cross_path, self.cross_interval)):
            if prefix is None or not module_name.startswith(prefix + "."):
                continue
            m = _INDEX.match(module_name[len(prefix):])
            if m:
                return int(m.group(1)) * scale
        return None

    def entry_layer(self, start: int) -> int:
        """The layer a replayed forward starts at for adapters from layer ``start`` up:
        ``start`` aligned down to a layer with a cross-attention block (Idefics v1)."""
        return start - start % self.cross_interval if self.cross_path else start


def decoder_layers(hf_model: nn.Module) -> DecoderLayers:
    """The :class:`DecoderLayers` of a transformers (vision-)language model."""
    decoder = hf_model.get_decoder()
    layers = getattr(decoder, "layers", None)
    if not isinstance(layers, nn.ModuleList):
        raise VlmAgentError(f"cannot find the decoder layers of {type(hf_model).__name__}")
    names = {id(m): n for n, m in hf_model.named_modules()}
    cross = getattr(decoder, "gated_cross_attn_layers", None)
    interval = int(getattr(decoder, "cross_layer_interval", 1) or 1)
    return DecoderLayers(names[id(layers)], len(layers),
                         names[id(cross)] if isinstance(cross, nn.ModuleList) else None,
                         interval)


def adapter_start(model: nn.Module, layers: DecoderLayers) -> int:
    """The lowest decoder layer that holds a trainable parameter, or 0 when anything
    below the decoder layers trains (embeddings, vision tower) or nothing is found: then
    there is no frozen part to keep. ``model`` is the transformers model (peft's LoRA
    layers inside it)."""
    lowest = None
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        layer = layers.layer_of(name)
        if layer is None:
            # Above the layers (final norm, output head) is fine; anything else is not.
            if name.startswith(layers.path.rsplit(".", 1)[0] + ".norm") or "lm_head" in name:
                continue
            return 0
        lowest = layer if lowest is None else min(lowest, layer)
    return 0 if lowest is None else layers.entry_layer(lowest)


class _Stop(Exception):
    """Raised by the entry hook in ``capture_only`` mode: the layers above are not run."""


class FrozenLowerLayers:
    """Keep and replay the hidden state entering decoder layer ``start`` (module doc)."""

    def __init__(self, hf_model: nn.Module, layers: DecoderLayers, start: int) -> None:
        if not 0 < start < layers.count:
            raise ValueError(f"start must be in 1..{layers.count - 1}, not {start}")
        self.start = start
        self.mode = "off"
        self.kept: list[Any] = []
        self._replay: Any = None
        modules = dict(hf_model.named_modules())
        layer_list = modules[layers.path]
        lower = list(layer_list[:start])
        entry = layer_list[start]
        if layers.cross_path is not None:
            blocks = modules[layers.cross_path]
            lower += list(blocks[:start // layers.cross_interval])
            entry = blocks[start // layers.cross_interval]
        for module in lower:
            module.forward = _skipping(self, module.forward)
        entry.register_forward_pre_hook(self._entry_hook, with_kwargs=True)

    def _entry_hook(self, module: nn.Module, args: tuple, kwargs: dict) -> tuple | None:
        if self.mode == "off":
            return None
        if self.mode == "replay":
            if args:
                return (self._replay, *args[1:]), kwargs
            return args, {**kwargs, "hidden_states": self._replay}
        hidden = args[0] if args else kwargs["hidden_states"]
        self.kept.append(hidden.detach())
        if self.mode == "stop":
            raise _Stop
        return None

    @contextlib.contextmanager
    def _mode(self, mode: str) -> Iterator[list[Any]]:
        self.mode, self.kept = mode, []
        try:
            yield self.kept
        finally:
            self.mode, self._replay = "off", None

    def capture(self) -> contextlib.AbstractContextManager[list[Any]]:
        """A normal forward inside the block; the list gets the hidden state (B, L, H)."""
        return self._mode("capture")

    @contextlib.contextmanager
    def capture_only(self) -> Iterator[list[Any]]:
        """A forward inside the block stops at layer ``start`` (swallowed here)."""
        with self._mode("stop") as kept:
            try:
                yield kept
            except _Stop:
                pass

    @contextlib.contextmanager
    def replay(self, hidden: Any) -> Iterator[None]:
        """A forward inside the block starts at layer ``start`` from ``hidden`` (B, L, H)."""
        with self._mode("replay"):
            self._replay = hidden
            yield


def _skipping(owner: FrozenLowerLayers, forward: Any) -> Any:
    """``forward``, except that while ``owner`` replays it returns its input unchanged."""

    def wrapped(*args: Any, **kwargs: Any) -> Any:
        if owner.mode == "replay":
            return args[0] if args else kwargs["hidden_states"]
        return forward(*args, **kwargs)

    return wrapped
