"""The decoder's forward over encoded states, to its last hidden states (no LM head here).

Two forwards with the same result (tests assert it to 1e-5 in fp32):

- packed (the ``"prefix"`` path): one forward of each state's packed row
  (:mod:`vlmagent.scoring.packing`), its 4D mask and explicit positions;
- per prompt (the ``"full"`` path, the reference): one forward per (state, action)
  prompt, as the paper's code; the model's own forward derives masks and positions,
  given the per-token modality types.

With LoRA adapters on the top layers only, the layers below them are frozen, so what
they make of a state's packed row never changes: with a :class:`FrozenLowerLayers
<vlmagent.models.layers.FrozenLowerLayers>` the packed forward computes it once per state
(a :class:`~vlmagent.scoring.encoding.LowerState`, kept on the CPU with the state's
encoding) and later forwards of the state start above those layers (``replay``).
"""

from __future__ import annotations

from typing import Any

import torch

from vlmagent.models.cross_attention import CrossAttentionImage
from vlmagent.models.families import Family
from vlmagent.scoring.encoding import EncodedStates, LowerState, merge_encoded
from vlmagent.scoring.model import ModelParts
from vlmagent.scoring.packing import PackedRows, RowPacker, check_prefix_attention


def frozen_lower_layers(hf_model: Any) -> Any:
    """A :class:`~vlmagent.models.layers.FrozenLowerLayers` over the layers below the
    lowest adapted one, or None when the adapters start at the bottom layer."""
    from vlmagent.models.layers import FrozenLowerLayers, adapter_start, decoder_layers

    layers = decoder_layers(hf_model)
    start = adapter_start(hf_model, layers)
    return FrozenLowerLayers(hf_model, layers, start) if start > 0 else None


class ScoringForward:
    """Runs the decoder on one prompt or on packed rows (module doc)."""

    def __init__(self, parts: ModelParts, family: Family, packer: RowPacker,
                 cross_attention: CrossAttentionImage | None, frozen_lower: Any = None
                 ) -> None:
        self.parts = parts
        self.family = family
        self.packer = packer
        #: The image inputs of a family that cross-attends to the image, else None.
        self.cross_attention = cross_attention
        #: Set when the layers below the adapters are frozen and their output is kept per
        #: state (packed forwards only).
        self.frozen_lower = frozen_lower

    def model_images(self, images: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Image inputs as the model's forward takes them, on its device."""
        out = {k: v.to(self.parts.device) for k, v in images.items()}
        if self.family.flat_pixel_values:
            out["pixel_values"] = out["pixel_values"].flatten(0, 1)  # (B * P, D)
        return out

    def run(self, ids: torch.Tensor, mask: Any, pos: torch.Tensor | None,
            extra: dict[str, Any]) -> Any:
        return self.parts.decoder()(
            input_ids=ids, attention_mask=mask, position_ids=pos, use_cache=False, **extra,
        )

    # ----------------------------------------------------------------- one prompt
    def prompt_hidden(self, enc: EncodedStates, b: int, a: int
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """The ids (1, T) of state ``b``'s prompt for action ``a`` and its last hidden
        states (T, H), from a forward of that prompt alone."""
        dev = self.parts.device
        seq = enc.seqs[b][a]
        ids = torch.tensor([seq], device=dev)  # (1, T)
        mask = torch.ones_like(ids)
        pos = torch.arange(len(seq), device=dev)[None]
        extra = self._prompt_extras(enc, b, a)
        if self.family.token_type_key and enc.image_inputs is not None:
            # As the processor's: the model derives M-RoPE positions (Qwen-VL) or
            # the bidirectional image mask (Gemma 3) from them.
            extra[self.family.token_type_key] = (ids == self.parts.image_token_id()).long()
            if self.family.mrope:
                pos = None  # the model's own get_rope_index
        return ids, self.run(ids, mask, pos, extra).last_hidden_state[0]  # (T, H)

    def _prompt_extras(self, enc: EncodedStates, b: int, a: int) -> dict[str, Any]:
        if self.cross_attention is not None:
            return self.cross_attention.prompt_inputs(enc, b, a, self.parts.dtype,
                                                      self.parts.device)
        if enc.image_inputs is None:
            return {}
        return self.model_images({k: v[b:b + 1] for k, v in enc.image_inputs.items()})

    # ----------------------------------------------------------------- packed rows
    def packed_hidden(self, enc: EncodedStates) -> tuple[torch.Tensor, PackedRows,
                                                         list[LowerState] | None]:
        """The last hidden states (B, L, H) of ``enc``'s packed rows, the rows, and the
        states' :class:`LowerState` (when the layers below the adapters are frozen)."""
        # Also when the scorer's ``mode`` was switched after it was built.
        check_prefix_attention(self.parts.text_config())
        dev = self.parts.device
        packed = self.packer.pack(enc)
        mask = self.packer.mask(packed)
        lower = None
        if self.frozen_lower is None:
            extra = self._packed_extras(enc, packed)
            hidden = self.run(packed.ids.to(dev), mask, packed.rope_pos.to(dev),
                              extra).last_hidden_state
        else:
            # The layers below the adapters are frozen: their output for each state is
            # computed once (kept with its encoding) and the forward starts above them.
            lower = self._lower_states(enc, packed, mask)
            start = torch.zeros(packed.ids.shape[0], packed.ids.shape[1],
                                lower[0].hidden.shape[-1], dtype=self.parts.dtype, device=dev)
            for b, st in enumerate(lower):
                start[b, :st.hidden.shape[0]] = st.hidden.to(dev)
            feats = None
            if self.cross_attention is not None and enc.image_inputs is not None:
                feats = torch.stack([st.image_features for st in lower]).to(dev,
                                                                            self.parts.dtype)
            extra = self._packed_extras(enc, packed, image_features=feats)
            with self.frozen_lower.replay(start):
                hidden = self.run(packed.ids.to(dev), mask, packed.rope_pos.to(dev),
                                  extra).last_hidden_state
        return hidden, packed, lower

    def _lower_states(self, enc: EncodedStates, packed: PackedRows, mask: Any
                      ) -> list[LowerState]:
        """Every state's :class:`LowerState`: those ``enc`` carries, the others computed
        by a forward of just their rows that stops below the first adapted layer."""
        known = enc.lower_states()
        missing = [b for b, st in enumerate(known) if st is None]
        if not missing:
            return known  # type: ignore[return-value]
        sub = enc if len(missing) == enc.batch_size else merge_encoded(
            [enc.select(b) for b in missing])
        sub_packed = packed if sub is enc else self.packer.pack(sub)
        sub_mask = mask if sub is enc else self.packer.mask(sub_packed)
        dev = self.parts.device
        with torch.no_grad(), self.frozen_lower.capture_only() as kept:
            extra = self._packed_extras(sub, sub_packed)
            self.run(sub_packed.ids.to(dev), sub_mask, sub_packed.rope_pos.to(dev), extra)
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

    def _packed_extras(self, enc: EncodedStates, packed: PackedRows,
                       image_features: torch.Tensor | None = None) -> dict[str, Any]:
        """The packed rows' image inputs (a cross-attending family: ``image_features``, kept
        with the states, or computed, and the per-token image mask)."""
        if self.cross_attention is not None:
            return self.cross_attention.packed_inputs(enc, packed, self.parts.dtype,
                                                      self.parts.device, image_features)
        if enc.image_inputs is None:
            return {}
        return self.model_images(enc.image_inputs)
