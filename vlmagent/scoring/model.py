"""The parts of the scored model that packing, the forward and the LM head read.

Each is looked up on every use, not kept: the model may be moved to another device or
cast after the scorer is built, and the compute dtype and device are those of its
``lm_head`` at the time of the call.
"""

from __future__ import annotations

from typing import Any

import torch

from vlmagent.models.families import text_config, text_hidden_size


class ModelParts:
    """A (possibly LoRA-wrapped) Hugging Face model, seen through the parts scoring uses."""

    def __init__(self, model: Any) -> None:
        self.model = model

    @property
    def hf_model(self) -> Any:
        """The transformers model under any peft wrapper (LoRA layers are inside it)."""
        m = self.model
        return m.get_base_model() if hasattr(m, "get_base_model") else m

    def decoder(self) -> Any:
        """The model without its LM head (what returns the last hidden states)."""
        hf = self.hf_model
        return getattr(hf, hf.base_model_prefix)

    def lm_head(self) -> Any:
        return self.hf_model.get_output_embeddings()

    @property
    def hidden_size(self) -> int:
        return text_hidden_size(self.hf_model.config)

    @property
    def dtype(self) -> torch.dtype:
        return self.lm_head().weight.dtype if self.lm_head().weight.is_floating_point() \
            else torch.float32

    @property
    def device(self) -> torch.device:
        return self.lm_head().weight.device

    def text_config(self) -> Any:
        return text_config(self.hf_model.config)

    def image_token_id(self) -> int:
        cfg = self.hf_model.config
        return int(cfg.image_token_id)
