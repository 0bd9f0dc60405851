"""A stand-in for the Qwen-VL processors where transformers cannot build them.

``Qwen2VLProcessor``, ``Qwen2_5_VLProcessor`` and ``Qwen3VLProcessor`` (transformers 5.27)
check the class of their video processor while being constructed, and without
torchvision that check fails (``VIDEO_PROCESSOR_MAPPING has no attribute
'_extra_content'``), even with ``video_processor=None``. Their image path needs nothing
of the video processor, so :class:`QwenVLImageProcessor` does the same for images:

- the image processor (``AutoImageProcessor``: the PIL ``Qwen2VLImageProcessorPil`` here)
  gives ``pixel_values`` (every image's patches concatenated) and ``image_grid_thw``;
- each ``<|image_pad|>`` of the text, in order, becomes ``prod(grid_thw) // merge_size**2``
  copies of itself (the processors' ``replace_image_token``);
- the tokenizer tokenizes the expanded text; ``mm_token_type_ids`` is 1 on image tokens
  (``ProcessorMixin.create_mm_token_type_ids``), which the model needs for its M-RoPE
  positions (``get_rope_index``).

:func:`vlmagent.models.loading.load_model` uses it only when ``AutoProcessor`` fails; with
torchvision (a usual GPU machine) the real processor loads and is used the same way.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

IMAGE_PAD = "<|image_pad|>"
CHAT_TEMPLATE_FILE = "chat_template.jinja"


class QwenVLImageProcessor:
    """The image + text part of a Qwen-VL processor (no video)."""

    def __init__(self, image_processor: Any, tokenizer: Any, chat_template: str | None = None
                 ) -> None:
        self.image_processor = image_processor
        self.tokenizer = tokenizer
        self.chat_template = chat_template or getattr(tokenizer, "chat_template", None)
        self.image_token = getattr(tokenizer, "image_token", None) or IMAGE_PAD
        self.image_token_id = tokenizer.convert_tokens_to_ids(self.image_token)

    def __call__(self, text: str | list[str] | None = None, images: Any = None, *,
                 return_tensors: str | None = "pt", **kwargs: Any) -> Any:
        """Like ``Qwen2_5_VLProcessor(text=..., images=...)``; other keywords go to the
        tokenizer (``padding``, ``add_special_tokens``, ...)."""
        from transformers import BatchFeature

        texts = [text] if isinstance(text, str) else list(text or [])
        flat = _flatten(images)
        data: dict[str, Any] = {}
        if flat:
            out = self.image_processor(flat, return_tensors=return_tensors)
            grid = out["image_grid_thw"]
            merge = int(self.image_processor.merge_size) ** 2
            counts = [int(g.prod()) // merge for g in grid]
            texts = self._expand(texts, counts)
            data.update(out)
        enc = self.tokenizer(texts, return_tensors=return_tensors, **kwargs)
        data.update(enc)
        ids = enc["input_ids"]
        data["mm_token_type_ids"] = (ids == self.image_token_id).long() if hasattr(ids, "long") \
            else [[int(t == self.image_token_id) for t in row] for row in ids]
        return BatchFeature(data)

    def _expand(self, texts: list[str], counts: list[int]) -> list[str]:
        todo = iter(counts)
        out = []
        for t in texts:
            parts = t.split(self.image_token)
            pieces = [parts[0]]
            for rest in parts[1:]:
                try:
                    n = next(todo)
                except StopIteration:
                    raise ValueError("more image placeholders in the text than images") from None
                pieces.append(self.image_token * n + rest)
            out.append("".join(pieces))
        if next(todo, None) is not None:
            raise ValueError("more images than image placeholders in the text")
        return out

    def apply_chat_template(self, messages: list[dict], **kwargs: Any) -> Any:
        return self.tokenizer.apply_chat_template(messages, chat_template=self.chat_template,
                                                  **kwargs)

    def save_pretrained(self, directory: str | os.PathLike) -> None:
        """Tokenizer, image processor and chat template, in the files the hub
        checkpoints use (so ``AutoProcessor`` loads the directory where it can)."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        self.tokenizer.save_pretrained(out)
        self.image_processor.save_pretrained(out)
        if self.chat_template:
            (out / CHAT_TEMPLATE_FILE).write_text(self.chat_template)

    @classmethod
    def from_pretrained(cls, source: str, **kwargs: Any) -> QwenVLImageProcessor:
        """From a local directory or hub id (``local_files_only`` etc. in ``kwargs``)."""
        from transformers import AutoImageProcessor, AutoTokenizer

        image_processor = AutoImageProcessor.from_pretrained(source, **kwargs)
        tokenizer = AutoTokenizer.from_pretrained(source, **kwargs)
        template = getattr(tokenizer, "chat_template", None)
        if not template and Path(source, CHAT_TEMPLATE_FILE).is_file():
            template = Path(source, CHAT_TEMPLATE_FILE).read_text()
        return cls(image_processor, tokenizer, template)


def _flatten(images: Any) -> list[Any]:
    if images is None:
        return []
    if not isinstance(images, (list, tuple)):
        return [images]
    return [im for item in images for im in _flatten(item)]
