"""Tiny model builders, loading (local dir / hub id / errors), LoRA targets, dry run."""

from __future__ import annotations

import json
import shutil
import time

import pytest
import torch

from vlmagent.agents.dry_run import dry_run_report
from vlmagent.agents.heads import ValueHead
from vlmagent.agents.vlm import VLMConfig
from vlmagent.errors import VlmAgentError
from vlmagent.models.families import FAMILIES, family_for_model_type
from vlmagent.models.loading import load_model
from vlmagent.models.lora import apply_lora, count_lora_parameters, resolve_targets
from vlmagent.models.quant import resolve_device, resolve_dtype, resolve_quantize
from vlmagent.testing.tiny import TINY_FAMILIES, build_tiny_model

# HuggingFaceM4/idefics-9b-instruct's config.json (the values that shape the weights).
IDEFICS_9B = {
    "model_type": "idefics",
    "architectures": ["IdeficsForVisionText2Text"],
    "vocab_size": 32000,
    "additional_vocab_size": 2,
    "hidden_size": 4096,
    "intermediate_size": 11008,
    "num_hidden_layers": 32,
    "num_attention_heads": 32,
    "cross_layer_interval": 4,
    "qk_layer_norms": False,
    "use_resampler": True,
    "tie_word_embeddings": False,
    "max_position_embeddings": 2048,
    "rms_norm_eps": 1e-6,
    "vision_config": {
        "embed_dim": 1280, "image_size": 224, "intermediate_size": 5120, "patch_size": 14,
        "num_attention_heads": 16, "num_hidden_layers": 32,
    },
    "perceiver_config": {
        "resampler_depth": 6, "resampler_head_dim": 96, "resampler_n_heads": 16,
        "resampler_n_latents": 64, "qk_layer_norms_perceiver": False,
    },
}


@pytest.mark.slow
@pytest.mark.parametrize("family", TINY_FAMILIES, ids=TINY_FAMILIES)
def test_tiny_models_load_through_the_model_dir_path(tiny_model_dir, family):
    lm = load_model(str(tiny_model_dir(family)))
    assert lm.family.name == family
    assert lm.model.config.model_type == family
    assert lm.is_vlm == (family != "llama")
    assert lm.dtype == torch.float32 and lm.device.type == "cpu" and lm.quantize == "none"
    assert not any(p.requires_grad for p in lm.model.parameters())  # frozen base
    tok = lm.tokenizer
    assert tok.is_fast
    # Trained on the env vocabulary: words are whole tokens, not bytes.
    assert tok.convert_ids_to_tokens(tok(" move forward", add_special_tokens=False)["input_ids"]
                                     ) == ["Ġmove", "Ġforward"]
    if family != "llama":
        assert tok.convert_tokens_to_ids("<image>") != tok.unk_token_id


def test_tiny_build_is_deterministic_in_the_seed(tmp_path):
    a = build_tiny_model("idefics", tmp_path / "a", seed=3)
    b = build_tiny_model("idefics", tmp_path / "b", seed=3)
    c = build_tiny_model("idefics", tmp_path / "c", seed=4)
    sa, sb, sc = (load_model(str(d)).model.state_dict() for d in (a, b, c))
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(not torch.equal(sa[k], sc[k]) for k in sa)
    cfg = json.loads((a / "config.json").read_text())
    assert cfg["alpha_initializer"] == "ones"  # gated cross-attention is not a no-op


def test_unknown_family_names_the_supported_ones(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(VlmAgentError) as err:
        load_model(str(tmp_path))
    msg = str(err.value)
    assert "unsupported model family 'bert'" in msg and "idefics" in msg and "llava" in msg
    assert "\n" not in msg
    with pytest.raises(VlmAgentError, match="unsupported"):
        family_for_model_type("t5")


def test_missing_directories_are_user_errors(tmp_path):
    with pytest.raises(VlmAgentError, match="does not exist"):
        load_model(str(tmp_path / "nope"))
    with pytest.raises(VlmAgentError, match="no config.json"):
        load_model(str(tmp_path))


def test_a_missing_bundled_model_is_a_user_error(tmp_path, monkeypatch):
    import vlmagent.models.loading as loading

    monkeypatch.setattr(loading, "bundled_model_dir", lambda name="tiny": tmp_path / "gone")
    for value in (None, "", "tiny"):
        with pytest.raises(VlmAgentError, match="bundled model vlmagent-tiny is missing"):
            load_model(value)


def test_offline_hub_id_fails_fast_with_one_line():
    t0 = time.monotonic()
    with pytest.raises(VlmAgentError) as err:
        load_model("HuggingFaceM4/idefics-9b-instruct")
    assert time.monotonic() - t0 < 10
    msg = str(err.value)
    assert "download it first or pass a local directory" in msg and "\n" not in msg


def test_unreachable_hub_without_offline_flag_fails_fast(monkeypatch):
    from huggingface_hub import constants

    # Not offline, but nothing answers: one probe, no retries.
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setattr(constants, "ENDPOINT", "http://127.0.0.1:9")
    t0 = time.monotonic()
    with pytest.raises(VlmAgentError, match="download it first or pass a local directory"):
        load_model("someone/some-model-that-is-not-cached")
    assert time.monotonic() - t0 < 10


def test_device_dtype_quantize_resolution():
    cpu = torch.device("cpu")
    assert resolve_dtype("auto", cpu) == torch.float32
    assert resolve_dtype("auto", torch.device("cuda")) == torch.bfloat16
    assert resolve_quantize("auto", cpu) == "none"
    assert resolve_quantize("auto", torch.device("cuda")) == "4bit"
    for bad in (lambda: resolve_dtype("fp8"), lambda: resolve_quantize("2bit"),
                lambda: resolve_device("tpu")):
        with pytest.raises(VlmAgentError):
            bad()
    if not torch.cuda.is_available():
        with pytest.raises(VlmAgentError, match="CUDA"):
            resolve_device("cuda")


def _lora_modules(peft_model) -> set[str]:
    """Paths (in the base model) of the modules that got adapters."""
    return {n.rsplit(".lora_A", 1)[0].removeprefix("base_model.model.")
            for n, _ in peft_model.named_parameters() if ".lora_A" in n}


def test_lora_targets_default_language_names_regex(tiny_idefics_dir):
    fam = FAMILIES["idefics"]
    assert resolve_targets(None, fam) == ["q_proj", "k_proj", "v_proj"]
    assert resolve_targets("q_proj, v_proj", fam) == ["q_proj", "v_proj"]
    assert resolve_targets("language", fam) == fam.language_regex
    with pytest.raises(VlmAgentError, match="regex"):
        resolve_targets("(unclosed", fam)

    default = _lora_modules(apply_lora(load_model(str(tiny_idefics_dir)).model, fam))
    # Every module: language model, vision tower, resampler and cross-attention.
    for part in ("model.layers.", "vision_model", "perceiver_resampler", "gated_cross_attn"):
        assert any(part in m for m in default), part
    language = _lora_modules(apply_lora(load_model(str(tiny_idefics_dir)).model, fam,
                                        targets="language"))
    assert language and language < default
    assert all(m.startswith("model.layers.") and ".self_attn." in m for m in language)
    with pytest.raises(VlmAgentError, match="matched nothing"):
        apply_lora(load_model(str(tiny_idefics_dir)).model, fam, targets="no_such_proj")


def test_idefics_9b_lora_count_on_the_meta_device():
    from accelerate import init_empty_weights
    from transformers import IdeficsConfig, IdeficsForVisionText2Text

    with init_empty_weights():
        model = IdeficsForVisionText2Text(IdeficsConfig(**IDEFICS_9B))
        base = sum(p.numel() for p in model.parameters())
        peft_model = apply_lora(model, FAMILIES["idefics"])
    lora = count_lora_parameters(peft_model)
    assert lora == 79_003_648
    assert round(100 * lora / (base + lora), 3) == 0.877
    assert next(peft_model.parameters()).device.type == "meta"


def _parameters(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_dry_run_on_a_config_only_directory(tmp_path, tiny_idefics_dir):
    only = tmp_path / "tiny-config-only"
    only.mkdir()
    shutil.copy(tiny_idefics_dir / "config.json", only / "config.json")
    report = dry_run_report(VLMConfig(model=str(only)), 5)
    assert set(report) >= {"family", "total_params", "trainable_params", "lora_params",
                           "value_head_params", "weight_bytes"}
    real = load_model(str(tiny_idefics_dir)).model
    base = sum(p.numel() for p in real.parameters())
    lora = count_lora_parameters(apply_lora(real, FAMILIES["idefics"]))
    hidden = real.config.hidden_size
    assert report["family"] == "idefics"
    assert report["lora_params"] == lora
    assert report["value_head_params"] == _parameters(ValueHead(hidden))
    assert report["trainable_params"] == lora + report["value_head_params"]
    assert report["total_params"] == base + report["trainable_params"]
    assert report["weight_bytes"] == 4 * report["total_params"]  # fp32, nothing quantized


@pytest.mark.slow
def test_dry_run_idefics_9b_weight_bytes_follow_the_quantization(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps(IDEFICS_9B))
    q4 = dry_run_report(VLMConfig(model=str(tmp_path), quantize="4bit", dtype="bf16"), 5)
    bf16 = dry_run_report(VLMConfig(model=str(tmp_path), quantize="none", dtype="bf16"), 5)
    q8 = dry_run_report(VLMConfig(model=str(tmp_path), quantize="8bit", dtype="bf16"), 5)
    assert q4["lora_params"] == 79_003_648
    assert q4["total_params"] == bf16["total_params"] > 8_900_000_000
    # bf16 ~ 2 bytes/param; 8bit ~ 1; NF4 ~ 0.52 except lm_head/embeddings kept in bf16.
    assert 2 * bf16["total_params"] < bf16["weight_bytes"] < 2.1 * bf16["total_params"]
    assert 0.5 * bf16["weight_bytes"] < q8["weight_bytes"] < 0.6 * bf16["weight_bytes"]
    assert 0.28 * bf16["weight_bytes"] < q4["weight_bytes"] < 0.33 * bf16["weight_bytes"]


class _Loaded(Exception):
    """Raised by a patched from_pretrained to hand back what it was asked for."""


@pytest.mark.parametrize("quantize", ["4bit", "none"])
def test_each_process_loads_onto_its_own_gpu(tiny_idefics_dir, monkeypatch, quantize):
    """Under accelerate/torchrun (LOCAL_RANK set, 4 GPUs), rank 2 must ask from_pretrained
    for cuda:2: a 4-bit model cannot be moved after loading."""
    from transformers import AutoModelForImageTextToText

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 4)
    monkeypatch.setenv("LOCAL_RANK", "2")
    seen = {}

    def fake_from_pretrained(source, **kwargs):
        seen.update(kwargs)
        raise _Loaded

    monkeypatch.setattr(AutoModelForImageTextToText, "from_pretrained", fake_from_pretrained)
    assert resolve_device("auto") == torch.device("cuda:2")
    assert resolve_device("cuda") == torch.device("cuda:2")
    assert resolve_device("cuda:1") == torch.device("cuda:1")  # as given
    with pytest.raises(_Loaded):
        load_model(str(tiny_idefics_dir), device="auto", quantize=quantize)
    if quantize == "4bit":
        assert seen["device_map"] == {"": "cuda:2"}
        assert seen["quantization_config"].load_in_4bit
    else:
        assert "device_map" not in seen  # full precision: loaded, then moved to cuda:2
    monkeypatch.setenv("LOCAL_RANK", "4")
    with pytest.raises(VlmAgentError, match="LOCAL_RANK=4 has no GPU"):
        resolve_device("auto")


def test_the_kernels_offline_note_is_dropped_and_other_warnings_pass(caplog):
    """With ``HF_HUB_OFFLINE=1`` the ``kernels`` package (loaded with bitsandbytes) warns
    "Skipping publisher trust check ..." on every load; after :func:`quiet_libraries` that
    note, from the package's own function, no longer reaches the terminal, and any other
    warning of the same logger still does."""
    import logging

    hf_hub = pytest.importorskip("kernels._internals.hf_hub")
    from vlmagent.models.loading import quiet_libraries

    quiet_libraries()
    with caplog.at_level(logging.WARNING):
        hf_hub._check_trust_remote_code("kernels-community/quantization-bitsandbytes",
                                        local_files_only=True, trust_remote_code=False)
        logging.getLogger(hf_hub.__name__).warning("a real problem")
    messages = [r.getMessage() for r in caplog.records]
    assert messages == ["a real problem"]
