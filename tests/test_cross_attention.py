"""The image inputs of a family that cross-attends to the image (Idefics v1):
:class:`vlmagent.models.cross_attention.CrossAttentionImage` against what the model's own
processor makes, and the family flags that route scoring to it.

That scoring with these inputs equals the model's own forward (prefix == full == teacher
forcing, LoRA gradients, kept lower layers) is tested in ``test_scoring.py`` and
``test_lower_layers.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlmagent.models.cross_attention import CrossAttentionImage
from vlmagent.models.families import FAMILIES, Family


def _image(seed: int = 0):
    from PIL import Image

    return Image.fromarray(np.random.RandomState(seed).randint(0, 256, (40, 40, 3),
                                                               dtype=np.uint8))


@pytest.fixture(scope="module")
def idefics(loaded):
    lm = loaded("idefics")
    return lm, CrossAttentionImage(lm.model, lm.processor)


def test_token_mask_and_pixels_are_the_processors(idefics):
    """A token may attend to the image from the ``<image>`` token on, until an
    end-of-document token, and again after the next image: as ``IdeficsProcessor``."""
    lm, cross = idefics
    eos = lm.tokenizer.eos_token
    out = lm.processor(text=[["User:", _image(0), f"a wall{eos} next", _image(1), "x"]],
                       return_tensors="pt")
    ids = out["input_ids"][0].tolist()
    expected = out["image_attention_mask"][0].amax(-1).tolist()  # (L, images) -> (L,)
    assert 0 in expected[expected.index(1):]  # the end of document really stops it
    assert cross.token_mask(ids) == expected
    assert cross.token_masks([[ids, ids[:3]]], use_image=False) == [[[0] * len(ids), [0] * 3]]
    pixels = cross.pixel_inputs([_image(0), _image(1)])["pixel_values"]  # (B, 1, 3, H, W)
    assert torch.equal(pixels[:, 0], out["pixel_values"][0])


def test_features_give_the_models_own_forward(idefics):
    """The precomputed features under :attr:`feature_key` stand for the pixels."""
    lm, cross = idefics
    out = lm.processor(text=[["User:", _image(0), "a wall"]], return_tensors="pt")
    kw = {k: out[k] for k in ("input_ids", "attention_mask", "image_attention_mask")}
    with torch.no_grad():
        own = lm.model(**kw, pixel_values=out["pixel_values"]).logits
        feats = cross.features(out["pixel_values"], 1, torch.float32, torch.device("cpu"))
        given = lm.model(**kw, **{cross.feature_key: feats}).logits
        blank = cross.features(None, 1, torch.float32, torch.device("cpu"))
    assert cross.feature_key == "perceiver_embeddings"  # the tiny model has a resampler
    assert torch.allclose(own, given, atol=1e-6)
    assert blank.shape == (1, 1, lm.model.config.vision_config.embed_dim) and not blank.any()


def test_only_a_cross_attending_family_builds_its_own_image_inputs():
    for fam in FAMILIES.values():
        assert fam.processor_expands_image or fam.cross_attends_image, fam.name
    with pytest.raises(ValueError, match="cross-attends"):
        Family("x", ("x",), True, r".*", processor_expands_image=False)
    assert [f.name for f in FAMILIES.values() if f.cross_attends_image] == ["idefics"]
    assert [f.name for f in FAMILIES.values() if f.additional_vocab] == ["idefics"]
