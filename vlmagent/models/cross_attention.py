"""The image inputs of a family whose language model cross-attends to the image
(:attr:`Family.cross_attends_image <vlmagent.models.families.Family.cross_attends_image>`:
Idefics v1).

Such a model keeps one ``<image>`` token in the text (nothing to expand) and reads the
image through gated cross-attention layers, which take three things the other families'
forwards never see:

- ``pixel_values`` of shape (B, images=1, 3, H, W), from the processor's image processor
  (its processor proper takes interleaved lists, not the prompt strings we tokenize);
- the image features, computed here once per state (the vision tower, then the perceiver
  resampler when ``config.use_resampler``) and passed to every forward of the state as
  ``perceiver_embeddings`` / ``image_encoder_embeddings``: the model's cross-attention
  has no cache, and a packed row or a kept lower-layer state needs them without pixels;
- a per-token image-attention mask (B, L, 1): as ``IdeficsProcessor`` makes it, a token
  attends to the image from the ``<image>`` token on, until an end-of-document token.

:class:`~vlmagent.scoring.ActionScorer` calls :class:`CrossAttentionImage` only where the
family says so; everything else of scoring is the same as for the other families.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch


class CrossAttentionImage:
    """Image inputs for a model that cross-attends to image features (module doc)."""

    def __init__(self, hf_model: Any, processor: Any) -> None:
        #: The transformers model (under any peft wrapper; LoRA layers are inside it).
        self.hf_model = hf_model
        self.processor = processor
        self.tokenizer = getattr(processor, "tokenizer", processor)

    @property
    def feature_key(self) -> str:
        """The forward keyword of the precomputed image features."""
        return ("perceiver_embeddings" if self.hf_model.config.use_resampler
                else "image_encoder_embeddings")

    # ----------------------------------------------------------------- encoding
    def pixel_inputs(self, images: Sequence[Any]) -> dict[str, torch.Tensor]:
        """``pixel_values`` (B, 1, 3, H, W) of one PIL image per state."""
        pv = self.processor.image_processor(images, return_tensors="pt")
        pv = pv["pixel_values"] if not isinstance(pv, torch.Tensor) else pv
        if pv.ndim == 4:  # (B, 3, H, W) -> (B, images=1, 3, H, W)
            pv = pv[:, None]
        return {"pixel_values": pv}

    def token_mask(self, seq: Sequence[int]) -> list[int]:
        """1 where a token of ``seq`` may attend to the image: as ``IdeficsProcessor``, once
        the ``<image>`` token has been seen, until an end-of-document token."""
        image_id = self.tokenizer.convert_tokens_to_ids("<image>")
        eos = self.tokenizer.eos_token_id
        seen, eod, out = False, False, []
        for t in seq:
            if t == image_id:
                seen, eod = True, False
            out.append(1 if seen and not eod else 0)
            if t == eos:
                eod = True
        return out

    def token_masks(self, seqs: Sequence[Sequence[Sequence[int]]], use_image: bool
                    ) -> list[list[list[int]]]:
        """(B, A) the :meth:`token_mask` of every prompt; all 0 without an image."""
        return [[self.token_mask(s) if use_image else [0] * len(s) for s in row]
                for row in seqs]

    # ----------------------------------------------------------------- forward inputs
    def features(self, pixel_values: torch.Tensor | None, batch: int, dtype: torch.dtype,
                 device: torch.device) -> torch.Tensor:
        """The image features of ``batch`` states, one image each: (B, S, D)."""
        hf = self.hf_model
        cfg = hf.config
        if pixel_values is None:
            # No image: one zero feature that no token may attend to (gate = 0).
            return torch.zeros(batch, 1, cfg.vision_config.embed_dim, dtype=dtype, device=device)
        decoder = getattr(hf, hf.base_model_prefix)
        pv = pixel_values.flatten(0, 1).to(device, dtype)
        feats = decoder.vision_model(pixel_values=pv).last_hidden_state
        if cfg.use_resampler:
            feats = decoder.perceiver_resampler(feats)
        return feats  # (B, S, D)

    # ``enc`` below is the scorer's ``EncodedStates`` and ``packed`` its packed rows (this
    # module sits below :mod:`vlmagent.scoring` and does not import it).
    def prompt_inputs(self, enc: Any, b: int, a: int, dtype: torch.dtype,
                      device: torch.device) -> dict[str, torch.Tensor]:
        """The forward's image inputs for the prompt of state ``b``, action ``a`` alone."""
        pv = None if enc.image_inputs is None else enc.image_inputs["pixel_values"][b:b + 1]
        feats = self.features(pv, 1, dtype, device)
        img_mask = torch.tensor(enc.image_masks[b][a], device=device)[None, :, None]  # (1, T, 1)
        return {self.feature_key: feats, "image_attention_mask": img_mask}

    def packed_inputs(self, enc: Any, packed: Any, dtype: torch.dtype,
                      device: torch.device, features: torch.Tensor | None = None
                      ) -> dict[str, torch.Tensor]:
        """The forward's image inputs for the packed rows of ``enc``: the features
        (computed here unless given, e.g. kept with the states) and every row's image
        mask, packed as its tokens are (prefix once, then each action's continuation)."""
        if features is None:
            pv = None if enc.image_inputs is None else enc.image_inputs["pixel_values"]
            features = self.features(pv, enc.batch_size, dtype, device)
        img = torch.zeros(enc.batch_size, packed.ids.shape[1], 1, dtype=torch.long)  # (B, L, 1)
        for b, row in enumerate(packed.rows):
            masks, p = enc.image_masks[b], packed.plen[b]
            flat = masks[0][:p] + [m for mask in masks for m in mask[p:]]
            img[b, :len(row), 0] = torch.tensor(flat, dtype=torch.long)
        return {self.feature_key: features, "image_attention_mask": img.to(device)}

    def kept_features(self, inputs: dict[str, Any]) -> torch.Tensor:
        """The image features among a forward's inputs (:meth:`packed_inputs`). (B, S, D)"""
        return inputs[self.feature_key]
