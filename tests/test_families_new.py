"""Qwen2-VL, Qwen2.5-VL, Qwen3-VL and Gemma 3: what makes them differ from the older families.

The exactness tests (prefix == full == teacher forcing, LoRA gradients) are parametrized
over these families in ``test_scoring.py``. Here: that the tiny models really exercise
what those tests must get right (M-RoPE positions, Gemma 3's bidirectional image
attention and sliding window), prompts, LoRA targets, the value head's width, and the
dry run on the published configs of Qwen2.5-VL-3B/7B and Gemma 3 4B.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from vlmagent.agents.heads import ValueHead
from vlmagent.cli import app
from vlmagent.errors import VlmAgentError
from vlmagent.models.families import family_for_model_type
from vlmagent.models.loading import load_model
from vlmagent.models.lora import apply_lora
from vlmagent.ppo.config import AGENT_PRESETS
from vlmagent.prompts import PromptBuilder
from vlmagent.scoring import ActionScorer

QWEN = ["qwen2_vl", "qwen2_5_vl", "qwen3_vl"]
NEW = [*QWEN, "gemma3"]
CONFIGS = Path(__file__).parent / "data" / "configs"
TEXT = "My mission is: get a yellow key.\nI see:\n- a red key 1 step ahead of me"
ACTIONS = ["move forward", "pick up the yellow key, then move left twice"]


def image(seed: int = 0):
    from PIL import Image

    return Image.fromarray(np.random.RandomState(seed).randint(0, 256, (40, 40, 3), dtype=np.uint8))


def model_inputs(lm, text: str = TEXT, action: str = ACTIONS[1]) -> dict:
    """The processor's inputs for one full action prompt, as a user would build them."""
    prompt = PromptBuilder(lm.processor, lm.family).build(text, [action])[0]
    return dict(lm.processor(text=[prompt.text], images=[[image()]], return_tensors="pt",
                             add_special_tokens=prompt.add_special_tokens))


# ----------------------------------------------------------------- the features are live
@pytest.mark.slow
@pytest.mark.parametrize("family", QWEN, ids=QWEN)
def test_mrope_positions_are_not_token_counts(loaded, family):
    """After the image, M-RoPE positions run behind the token index (a 5 x 5 token image
    advances them by 5, not 25), and the tiny model's outputs depend on it: continuing an
    action from the prefix's token count (1-D restarting) would be caught by the
    prefix == teacher forcing test."""
    lm = loaded(family)
    kw = model_inputs(lm)
    ids = kw["input_ids"]
    assert kw["image_grid_thw"].tolist() == [[1, 10, 10]]
    assert int(kw["mm_token_type_ids"].sum()) == 25  # 10 x 10 patches merged 2 x 2
    pos, _ = lm.model.model.get_rope_index(ids, mm_token_type_ids=kw["mm_token_type_ids"],
                                           image_grid_thw=kw["image_grid_thw"])
    t = ids.shape[1]
    assert pos.shape == (3, 1, t)
    assert int(pos[:, 0, -1].max()) == t - 1 - (25 - 5)  # the image spans 5 positions
    with torch.no_grad():
        own = lm.model(**kw).logits
        one_d = lm.model(**kw, position_ids=torch.arange(t)[None]).logits
    assert (own - one_d)[0, -10:].abs().max() > 1e-3


def test_gemma3_bidirectional_image_and_sliding_window_matter(loaded, tiny_model_dir):
    """Image tokens seeing their image's later tokens (``token_type_ids``) and the 24-token
    sliding window both change the tiny Gemma 3's outputs, so the packed masks are
    really tested; and the prompts are longer than the window."""
    from transformers import AutoConfig, Gemma3ForConditionalGeneration

    lm = loaded("gemma3")
    kw = model_inputs(lm)
    assert kw["input_ids"].shape[1] > 2 * lm.model.config.text_config.sliding_window
    assert int(kw["token_type_ids"].sum()) == 4
    causal = {k: v for k, v in kw.items() if k != "token_type_ids"}
    cfg = AutoConfig.from_pretrained(tiny_model_dir("gemma3"))
    cfg.text_config.sliding_window = 4096
    wide = Gemma3ForConditionalGeneration.from_pretrained(tiny_model_dir("gemma3"), config=cfg)
    with torch.no_grad():
        own = lm.model(**kw).logits[0, -10:]
        assert (own - lm.model(**causal).logits[0, -10:]).abs().max() > 1e-3
        assert (own - wide(**kw).logits[0, -10:]).abs().max() > 1e-3


def test_gemma3_model_applies_no_final_logit_softcapping(loaded):
    """The tiny config sets final_logit_softcapping = 0.5, yet the pinned
    Gemma3ForConditionalGeneration returns lm_head(hidden) uncapped: scoring uses lm_head
    as the model does (and matches its forward in test_scoring, where capping would show)."""
    lm = loaded("gemma3")
    cap = lm.model.config.text_config.final_logit_softcapping
    assert cap == 0.5
    kw = model_inputs(lm)
    with torch.no_grad():
        out = lm.model(**kw, output_hidden_states=True)
        head = lm.model.lm_head(out.hidden_states[-1])
    torch.testing.assert_close(out.logits, head)
    assert (torch.tanh(head / cap) * cap - head).abs().max() > 0.1


# ----------------------------------------------------------------- prompts, LoRA, value head
@pytest.mark.parametrize(("family", "user", "assistant"), [
    ("qwen2_5_vl", "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n"
     "<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>I am the agent",
     "?<|im_end|>\n<|im_start|>assistant\nBased on"),
    ("qwen3_vl", "<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>I am the agent",
     "?<|im_end|>\n<|im_start|>assistant\nBased on"),
    ("gemma3", "<s><start_of_turn>user\n<start_of_image>I am the agent",
     "?<end_of_turn>\n<start_of_turn>model\nBased on"),
], ids=["qwen2_5_vl", "qwen3_vl", "gemma3"])
def test_chat_template_user_turn_is_image_and_state_assistant_is_prefilled(
        loaded, family, user, assistant):
    lm = loaded(family)
    prompts = PromptBuilder(lm.processor, lm.family).build(TEXT, ACTIONS)
    text = prompts[1].text
    assert text.startswith(user)
    assert assistant in text
    assert text.endswith("the next best action would be to " + ACTIONS[1])
    assert text[prompts[1].action_start:prompts[1].action_end] == ACTIONS[1]
    assert text[:prompts[1].state_end].endswith("What's the next best action?")
    assert not prompts[1].add_special_tokens  # the template wrote them


@pytest.mark.parametrize("family", NEW, ids=NEW)
def test_language_lora_preset_is_the_language_models_qkv_only(loaded, family):
    lm = loaded(family)
    peft_model = apply_lora(load_model(str(lm.source)).model, lm.family, r=4,
                            targets="language")
    hit = {n.rsplit(".lora_A", 1)[0] for n, _ in peft_model.named_parameters() if ".lora_A" in n}
    layers = lm.model.config.text_config.num_hidden_layers
    assert len(hit) == 3 * layers
    assert all(".language_model." in m and m.rsplit(".", 1)[1] in ("q_proj", "k_proj", "v_proj")
               for m in hit)
    # The vision tower has attention too: it is left alone.
    assert any(k in n for n, _ in lm.model.named_modules() for k in ("visual", "vision_tower"))


@pytest.mark.slow
@pytest.mark.parametrize("family", NEW, ids=NEW)
def test_value_head_reads_the_text_models_hidden_size(loaded, family):
    lm = loaded(family)
    s = ActionScorer(lm.model, lm.processor, lm.family, PromptBuilder(lm.processor, lm.family))
    assert s.hidden_size == lm.model.config.text_config.hidden_size == 64
    with torch.no_grad():
        out = s.score(np.stack([np.asarray(image(0)), np.asarray(image(1))]), [TEXT, TEXT],
                      ACTIONS)
    assert out.value_hidden.shape == (2, 64)
    assert (out.value_hidden[0] - out.value_hidden[1]).abs().max() > 1e-4  # images differ


def test_unknown_family_lists_the_new_ones():
    with pytest.raises(VlmAgentError) as err:
        family_for_model_type("paligemma")
    msg = str(err.value)
    assert "\n" not in msg
    for name in ("qwen2_vl", "qwen2_5_vl", "qwen3_vl", "gemma3", "idefics", "llava"):
        assert f"{name} ({name})" in msg


# ----------------------------------------------------------------- dry run, real configs
# Published parameter counts (the hub's safetensors totals): 3.75B, 8.29B, 4.3B.
REAL = [
    ("qwen2_5_vl_3b", "Qwen2_5_VLForConditionalGeneration", 3_754_622_976),
    ("qwen2_5_vl_7b", "Qwen2_5_VLForConditionalGeneration", 8_292_166_656),
    ("gemma3_4b", "Gemma3ForConditionalGeneration", 4_300_079_472),
]


@pytest.mark.slow
@pytest.mark.parametrize(("name", "cls", "published"), REAL, ids=[r[0] for r in REAL])
def test_dry_run_on_the_published_configs_counts_the_real_model(name, cls, published):
    import transformers
    from transformers import AutoConfig

    directory = CONFIGS / name

    def dry_run(*extra):
        res = CliRunner().invoke(app, ["train", "--env", "fetch", "--model", str(directory),
                                       "--lora-targets", "language", "--dry-run", "--json",
                                       *extra])
        assert res.exit_code == 0, res.output
        return json.loads(res.output)

    report = dry_run("--lora-layers", "0")
    config = AutoConfig.from_pretrained(directory)
    with torch.device("meta"):
        model = getattr(transformers, cls)(config)
    assert report["family"] == config.model_type
    assert report["base_params"] == sum(p.numel() for p in model.parameters()) == published
    # LoRA r = 64 on q/k/v of every language-model layer.
    text = config.get_text_config()
    head = getattr(text, "head_dim", None) or text.hidden_size // text.num_attention_heads
    h, q, kv = text.hidden_size, text.num_attention_heads * head, text.num_key_value_heads * head
    per_layer = 64 * ((h + q) + 2 * (h + kv))
    assert report["lora_params"] == text.num_hidden_layers * per_layer
    # The default preset: the top ``lora_layers`` layers only.
    kept = AGENT_PRESETS["vlm"]["default"]["lora_layers"]
    assert dry_run()["lora_params"] == kept * per_layer
    with torch.device("meta"):
        head = ValueHead(h)
    assert report["value_head_params"] == sum(p.numel() for p in head.parameters())
    assert report["total_params"] == published + report["trainable_params"]


# ----------------------------------------------------------------- the train command
@pytest.mark.slow
@pytest.mark.parametrize("family", NEW, ids=NEW)
def test_train_command_runs_and_its_checkpoint_rebuilds(tiny_model_dir, tmp_path, family):
    """``vlmagent train --env fetch --model DIR``: the same path as a hub id, one update."""
    from vlmagent.checkpoint import rebuild_agent

    out = tmp_path / "run"
    res = CliRunner().invoke(app, [
        "train", "--env", "fetch", "--model", str(tiny_model_dir(family)), "--total-steps", "8",
        "--num-envs", "2", "--num-steps", "4", "--num-minibatches", "2", "--image-size", "48",
        "--lora-r", "4",
        "--eval-every", "0", "--final-eval-episodes", "0", "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output.strip().splitlines()[-1])
    assert summary["status"] == "completed" and summary["global_step"] == 8
    agent = rebuild_agent(out / "final")
    assert agent.describe()["family"] == family
    obs = {"image": np.stack([np.asarray(image(0).resize((48, 48)))] * 2),
           "text": [TEXT, "I see:\n- a wall 1 step to my north"]}
    with torch.no_grad():
        logits, value = agent.policy(obs)
    assert logits.shape == (2, 5) and value.shape == (2,)
    assert torch.isfinite(logits).all() and (logits[0] - logits[1]).abs().max() > 1e-4
