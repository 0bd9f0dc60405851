"""scripts/pretrain_tiny.py end to end on the --quick setting (seconds)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_pretrain_quick_writes_a_loadable_model(tmp_path) -> None:
    out = tmp_path / "model"
    res = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "pretrain_tiny.py"), "--out", str(out), "--quick",
         "--threads", "1", "--corpus", '{"text_prob": 1.0, "task_weights": {"spatial": 1.0}}'],
        capture_output=True, text=True, timeout=300,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads((out / "pretrain.json").read_text())
    # --corpus reached the corpus, and pretrain.json records it.
    assert summary["corpus"]["text_prob"] == 1.0
    assert summary["corpus"]["task_weights"] == {"spatial": 1.0}
    losses = [h["loss"] for h in summary["history"]]
    assert len(losses) == 2 and all(np.isfinite(losses))
    assert summary["config"]["steps"] == 4
    assert "stages" not in summary and "critic" not in summary  # --quick: one stage, no critic

    # --init continues a model for one stage: the bundled recipe's later stage and critic
    # (PretrainConfig.bundled()) are left out unless asked for.
    res = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "pretrain_tiny.py"), "--out",
         str(tmp_path / "more"), "--init", str(out), "--samples", "16", "--steps", "1",
         "--batch-size", "8", "--threads", "1"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    more = json.loads((tmp_path / "more" / "pretrain.json").read_text())
    assert more["config"]["init"] == str(out) and more["config"]["then"] == []
    assert "stages" not in more and "critic" not in more

    # It loads through the normal --model path and scores actions as an agent.
    from vlmagent.agents import make_agent
    from vlmagent.envs import make_env

    agent = make_agent("vlm", env="fetch", model=str(out), lora_r=4)
    obs, _ = make_env("fetch").reset(seed=0)
    probs = agent.action_probs({"image": obs["image"][None], "text": [obs["text"]]})
    assert probs.shape == (1, 5) and abs(float(probs.sum()) - 1) < 1e-5


@pytest.mark.parametrize("bad,said", [('{"bogus": 1}', "unknown fields ['bogus']"),
                                       ("[1", "not JSON"), ("[1]", "a JSON object")])
def test_a_bad_corpus_option_is_one_line(tmp_path, bad, said) -> None:
    res = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "pretrain_tiny.py"), "--out",
         str(tmp_path / "m"), "--corpus", bad], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and said in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "m").exists()


@pytest.mark.slow
def test_pretraining_is_seeded(tmp_path) -> None:
    from vlmagent.pretrain.train import PretrainConfig, pretrain

    cfg = PretrainConfig(samples=64, steps=2, batch_size=8, hidden=64, layers=1, intermediate=128,
                         vocab_size=600, log_every=1)
    a = pretrain(cfg, tmp_path / "a", log=lambda s: None)
    b = pretrain(cfg, tmp_path / "b", log=lambda s: None)
    assert [h["loss"] for h in a["history"]] == [h["loss"] for h in b["history"]]
    assert (tmp_path / "a" / "model.safetensors").read_bytes() == \
        (tmp_path / "b" / "model.safetensors").read_bytes()


def test_action_samples_are_scored_as_the_agent_scores_them() -> None:
    """An action sample's loss is minus the agent's (token-mean) Eq. 1 score of that action."""
    import torch

    from vlmagent.models.families import get_family
    from vlmagent.pretrain.corpus import iter_corpus, parse_action_answer
    from vlmagent.pretrain.train import (
        PretrainConfig,
        build_processor_and_model,
        lm_loss,
        make_scorers,
    )
    from vlmagent.prompts import PromptBuilder
    from vlmagent.scoring import ActionScorer

    samples = list(iter_corpus(40, seed=3, image_size=32))
    cfg = PretrainConfig(hidden=32, layers=1, heads=2, intermediate=64, vocab_size=600)
    processor, model = build_processor_and_model(
        cfg, [s.prompt + s.answer for s in samples])
    model.eval()
    sample = next(s for s in samples if s.task == "action")
    action = parse_action_answer(sample.answer)
    assert action is not None

    scorer, action_scorer = make_scorers(model, processor)
    with torch.no_grad():
        loss = lm_loss(scorer, sample.image[None], [sample.prompt], [sample.answer],
                       action_scorer)
        family = get_family("idefics")
        agent_scorer = ActionScorer(model, processor, family, PromptBuilder(processor, family),
                                    mode="full", action_norm="token")
        agent_ll = agent_scorer.score(sample.image[None], [sample.description], [action])
        whole = lm_loss(scorer, sample.image[None], [sample.prompt], [sample.answer])
    assert float(loss) == pytest.approx(-float(agent_ll.log_likelihoods[0, 0]), abs=1e-5)
    # Without the split, the template's tokens are in the mean: a different number.
    assert abs(float(whole) - float(loss)) > 1e-3


def test_a_generate_samples_decision_term_scores_its_action_after_its_reasoning() -> None:
    """``decision_weight``: a generate sample also scores the action inside <answer> given
    the prompt and its reasoning: the same tokens as the whole answer, only the action's
    own scored, equal to the full-forward reference path; weight 0 adds nothing."""
    import re

    import torch

    from vlmagent.models.families import get_family
    from vlmagent.pretrain.corpus import iter_corpus
    from vlmagent.pretrain.train import (
        PretrainConfig,
        build_processor_and_model,
        decision_encoding,
        lm_loss,
        make_scorers,
    )
    from vlmagent.prompts import PromptBuilder
    from vlmagent.scoring import ActionScorer

    samples = list(iter_corpus(60, seed=3, image_size=32))
    cfg = PretrainConfig(hidden=32, layers=1, heads=2, intermediate=64, vocab_size=600)
    processor, model = build_processor_and_model(cfg, [s.prompt + s.answer for s in samples])
    model.eval()
    sample = next(s for s in samples if s.task == "generate")
    head, action = re.fullmatch(r"(.*<answer>)(.*)</answer>", sample.answer).groups()
    scorer, action_scorer = make_scorers(model, processor)
    image = sample.image[None]
    dec = decision_encoding(scorer, image, sample.prompt, sample.answer)
    whole = scorer.encode(image, [sample.prompt], [sample.answer])
    assert dec.seqs == whole.seqs
    own = dec.seqs[0][0][dec.act_start[0][0]:dec.act_end[0][0]]
    assert processor.tokenizer.decode(own).strip() == action
    assert decision_encoding(scorer, image, sample.prompt, "move east") is None
    with torch.no_grad():
        base = lm_loss(scorer, image, [sample.prompt], [sample.answer], action_scorer)
        off = lm_loss(scorer, image, [sample.prompt], [sample.answer], action_scorer,
                      decision_weight=0.0)
        on = lm_loss(scorer, image, [sample.prompt], [sample.answer], action_scorer,
                     decision_weight=2.0)
        family = get_family("idefics")
        ref = ActionScorer(model, processor, family,
                           PromptBuilder(processor, family, state_template="{}",
                                         action_template=head + "{}</answer>"),
                           mode="full", action_norm="token")
        ref_ll = float(ref.score(image, [sample.prompt], [action]).log_likelihoods[0, 0])
    assert float(off) == float(base)
    assert float(on) == pytest.approx(float(base) - 2.0 * ref_ll, abs=1e-5)


@pytest.mark.slow
def test_a_second_stage_continues_from_a_model_dir(tmp_path) -> None:
    import torch

    from vlmagent.errors import VlmAgentError
    from vlmagent.pretrain.train import PretrainConfig, pretrain

    cfg = PretrainConfig(samples=64, steps=2, batch_size=8, hidden=64, layers=1, intermediate=128,
                         vocab_size=600, log_every=1)
    first = pretrain(cfg, tmp_path / "a", log=lambda s: None)
    # lr 0: the second stage must write back exactly the weights it started from.
    second = pretrain(PretrainConfig(samples=64, steps=2, batch_size=8, log_every=1, seed=1,
                                     lr=0.0, init=str(tmp_path / "a")), tmp_path / "b",
                      log=lambda s: None)
    assert second["parameters"] == first["parameters"]  # the size fields were ignored
    assert (tmp_path / "b" / "tokenizer.json").read_bytes() == \
        (tmp_path / "a" / "tokenizer.json").read_bytes()
    from safetensors.torch import load_file

    a, b = (load_file(tmp_path / d / "model.safetensors") for d in ("a", "b"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(VlmAgentError, match="not a model directory"):
        pretrain(PretrainConfig(samples=64, steps=1, batch_size=8, init=str(tmp_path)),
                 tmp_path / "c", log=lambda s: None)


@pytest.mark.slow
def test_a_recipes_later_stage_is_the_same_as_a_second_run_from_the_first(tmp_path) -> None:
    """``then``: one command for a curriculum. The two-stage recipe writes the same weights
    as the first stage's run followed by a second run ``init`` from its directory, and its
    pretrain.json records each stage's changes, corpus and losses."""
    from vlmagent.pretrain.recipe import trained_corpus
    from vlmagent.pretrain.train import PretrainConfig, pretrain

    size = dict(hidden=64, layers=1, intermediate=128, vocab_size=600)
    first = PretrainConfig(samples=64, steps=2, batch_size=8, log_every=1, **size)
    change = {"seed": 3, "steps": 3, "lr": 1e-3, "corpus_overrides": {"text_prob": 1.0}}
    both = pretrain(PretrainConfig(**{**first.__dict__, "then": [change]}), tmp_path / "ab",
                    log=lambda s: None)
    pretrain(first, tmp_path / "a", log=lambda s: None)
    pretrain(PretrainConfig(samples=64, steps=3, batch_size=8, log_every=1, seed=3, lr=1e-3,
                            corpus_overrides={"text_prob": 1.0}, init=str(tmp_path / "a")),
             tmp_path / "b", log=lambda s: None)
    assert (tmp_path / "ab" / "model.safetensors").read_bytes() == \
        (tmp_path / "b" / "model.safetensors").read_bytes()
    assert (tmp_path / "ab" / "tokenizer.json").read_bytes() == \
        (tmp_path / "a" / "tokenizer.json").read_bytes()
    record = json.loads((tmp_path / "ab" / "pretrain.json").read_text())
    assert record["config"]["then"] == [change] and len(record["history"]) == 2
    (stage,) = record["stages"]
    assert stage["changes"] == change and len(stage["history"]) == 3
    assert record["corpus"]["text_prob"] != 1.0 and stage["corpus"]["text_prob"] == 1.0
    assert trained_corpus(record) == stage["corpus"]
    assert record["final_loss"] == stage["final_loss"] == both["final_loss"]
    # Resumed from the first stage's folder: only the second stage trains, the same weights
    # and record (the first stage's own numbers carried over, and where they came from).
    recipe = PretrainConfig(**{**first.__dict__, "then": [change]})
    again = pretrain(recipe, tmp_path / "r", log=lambda s: None, resume_from=tmp_path / "a")
    assert (tmp_path / "r" / "model.safetensors").read_bytes() == \
        (tmp_path / "ab" / "model.safetensors").read_bytes()
    assert again["resumed_from"]["path"] == str(tmp_path / "a")
    assert again["resumed_from"]["stages"] == 1
    assert again["history"] == json.loads((tmp_path / "a" / "pretrain.json").read_text())["history"]
    assert again["stages"][0]["history"] == stage["history"]
    from vlmagent.errors import VlmAgentError

    for bad, said in [({"lr": 0.5}, "its stage 1 has lr 0.002, this recipe's 0.5"),
                      ({"corpus_overrides": {"text_prob": 0.9}}, "stage 1's corpus has text_prob"),
                      ({"then": []}, "it holds 2 stages, this recipe has 1")]:
        with pytest.raises(VlmAgentError, match=re.escape(said)):
            pretrain(PretrainConfig(**{**recipe.__dict__, **bad}), tmp_path / "x",
                     log=lambda s: None, resume_from=tmp_path / ("ab" if "then" in bad else "a"))


@pytest.mark.parametrize("then,said", [
    ('{"hidden": 128}', "stage 2: ['hidden'] cannot change after the first stage"),
    ('{"steps": 0}', "stage 2: pretraining needs steps >= 1"),
    ('{"corpus_overrides": {"bogus": 1}}', "--then corpus_overrides: unknown fields ['bogus']"),
    ('{"stepz": 1}', "--then: unknown fields ['stepz']"), ("[2]", "--then: a JSON object")])
def test_a_bad_stage_is_one_line_before_any_training(tmp_path, then, said) -> None:
    res = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "pretrain_tiny.py"), "--out",
         str(tmp_path / "m"), "--then", then], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and said in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "m").exists()


def test_closed_gates_start_as_the_text_model_alone() -> None:
    """gate_init "zeros": at initialisation the image changes nothing (the gated
    cross-attention adds 0); "ones" passes it through. cross_layer_interval thins the
    cross-attention blocks."""
    import torch

    from vlmagent.errors import VlmAgentError
    from vlmagent.pretrain.train import PretrainConfig, build_processor_and_model

    texts = ["User: I see a red ball.<end_of_utterance>\nAssistant: move left"] * 20
    logits = {}
    for gate in ("zeros", "ones"):
        cfg = PretrainConfig(hidden=64, layers=2, heads=4, intermediate=128, vocab_size=300,
                             gate_init=gate, cross_layer_interval=2)
        processor, model = build_processor_and_model(cfg, texts)
        assert len(model.model.gated_cross_attn_layers) == 1
        enc = processor.tokenizer(["<image> I see a red ball."], return_tensors="pt")
        outs = []
        for value in (0.0, 1.0):
            pixels = torch.full((1, 1, 3, 32, 32), value)
            with torch.no_grad():
                outs.append(model(input_ids=enc.input_ids, attention_mask=enc.attention_mask,
                                  pixel_values=pixels,
                                  image_attention_mask=torch.ones(1, enc.input_ids.shape[1], 1,
                                                                  dtype=torch.long)).logits)
        logits[gate] = outs
    assert torch.equal(logits["zeros"][0], logits["zeros"][1])
    assert not torch.allclose(logits["ones"][0], logits["ones"][1])
    _, every = build_processor_and_model(
        PretrainConfig(hidden=64, layers=2, heads=4, intermediate=128, vocab_size=300), texts)
    assert len(every.model.gated_cross_attn_layers) == 2  # the default: before every layer
    with pytest.raises(VlmAgentError, match="gate_init"):
        build_processor_and_model(PretrainConfig(gate_init="half"), texts)
    with pytest.raises(VlmAgentError, match="cross_layer_interval"):
        build_processor_and_model(PretrainConfig(layers=2, cross_layer_interval=3), texts)


def test_the_bundled_recipe_is_valid_and_never_shows_a_benchmark() -> None:
    """``PretrainConfig.bundled()``: each stage's corpus and the critic's pass the corpus's
    checks (weights, never a benchmark source) before anyone spends 90 minutes on them."""
    import dataclasses

    from vlmagent.pretrain.corpus import CorpusConfig, _check_config
    from vlmagent.pretrain.recipe import critic_config, stage_configs
    from vlmagent.pretrain.train import PretrainConfig

    cfg = PretrainConfig.bundled()
    stages = stage_configs(cfg)
    corpora = [CorpusConfig(**s.corpus_overrides) for s in stages]
    critic = critic_config(cfg)
    corpora.append(dataclasses.replace(corpora[-1], **critic.corpus_overrides))
    for corpus in corpora:
        _check_config(corpus, cfg.image_size)
    assert len(stages) == 2 and critic.steps == 3000 and critic.seed == cfg.seed
    assert corpora[1].minigrid_reasoning == "ahead_first" and stages[1].decision_weight == 1
    assert corpora[2].source_weights["vlmagent/GoToAmongGrey-v0"] == 0.30
    cfg.then[0]["steps"] = 1  # a copy: changing it never changes the recipe
    assert PretrainConfig.bundled().then[0]["steps"] == 1500
