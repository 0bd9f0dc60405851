"""The bundled vlmagent-tiny: loads offline as the default model, round-trips, and its
zero-shot policy beats the random agent on every benchmark (fixed evaluation seeds)."""

from __future__ import annotations

import numpy as np
import pytest

from vlmagent.agents import make_agent
from vlmagent.evaluate import evaluate
from vlmagent.models.loading import bundled_model_dir, load_model

#: Episodes per benchmark (fixed evaluation seeds, seed 0), and whether the paired
#: difference zero-shot - random must also exceed two standard errors. v7 (v6's policy,
#: 2026-12-25) at 200 episodes: FrozenLake 0.840 vs 0.000, Fetch 0.931 vs 0.296,
#: GoToRedBallGrey 0.512 vs 0.403 (v5's 0.530 had t 4.7). Until v4 the Fetch edge was small (t 1.3 at 200 episodes)
#: and only the mean was asserted there.
EPISODES = {"frozenlake": (20, True), "fetch": (40, True), "gotoredballgrey": (80, True)}


def test_bundled_model_is_small_and_complete() -> None:
    path = bundled_model_dir()
    for name in ("config.json", "model.safetensors", "tokenizer.json", "processor_config.json",
                 "README.md"):
        assert (path / name).is_file(), name
    size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    assert size < 10 * 10**6  # issue 30: the model folder stays under 10 MB


@pytest.mark.slow
def test_default_model_is_the_bundled_one_and_loads_offline() -> None:
    for value in (None, "tiny"):
        loaded = load_model(value)
        assert loaded.family.name == "idefics"
        assert type(loaded.model).__name__ == "IdeficsForVisionText2Text"
        assert loaded.source == str(bundled_model_dir())


def test_processor_and_tokenizer_round_trip(tmp_path) -> None:
    from transformers import AutoProcessor

    loaded = load_model("tiny")
    loaded.processor.save_pretrained(tmp_path)
    again = AutoProcessor.from_pretrained(tmp_path)
    text = "User: I am the agent in this minigrid world. I see:\n- a red ball 2 steps ahead of me"
    assert again.tokenizer(text)["input_ids"] == loaded.processor.tokenizer(text)["input_ids"]
    assert again.tokenizer.decode(again.tokenizer(text)["input_ids"],
                                  skip_special_tokens=True).endswith(text[-30:])
    from PIL import Image

    img = Image.fromarray(np.random.default_rng(0).integers(0, 255, (224, 224, 3), np.uint8))
    def pixels(processor):
        out = processor.image_processor([img], return_tensors="pt")
        return np.asarray(out if not hasattr(out, "keys") else out["pixel_values"])

    assert np.array_equal(pixels(loaded.processor), pixels(again))


@pytest.mark.slow
@pytest.mark.parametrize("env", list(EPISODES))
def test_zero_shot_beats_random(env: str) -> None:
    """Zero-shot beats random on the same evaluation seeds.

    Episodes are paired by seed (same map or layout). Where EPISODES asks for it, the mean
    of the per-seed differences must also exceed two standard errors of that mean (a
    one-sided test at about 2.3%). The seeds are fixed, so the outcome is deterministic:
    this checks the bundled model, it cannot flake.
    """
    n, significant = EPISODES[env]
    zero = evaluate(make_agent("vlm", env=env), env, episodes=n, seed=0)
    rand = evaluate(make_agent("random", env=env), env, episodes=n, seed=0)
    diff = np.array(zero.returns) - np.array(rand.returns)
    assert diff.mean() > 0, (zero.mean_return, rand.mean_return)
    if significant:
        stderr = diff.std(ddof=1) / np.sqrt(n)
        assert diff.mean() > 2 * stderr, (zero.mean_return, rand.mean_return, stderr)


def test_the_bundled_model_is_the_pretraining_defaults() -> None:
    """`python scripts/pretrain_tiny.py --out DIR` with no options is the bundled model's
    recipe: its pretrain.json records PretrainConfig.bundled() and the default CorpusConfig
    (what the one command trains; seeded, so the same weights), each later stage and the
    critic it ships included."""
    import dataclasses
    import json

    from vlmagent.pretrain.corpus import CorpusConfig
    from vlmagent.pretrain.train import PretrainConfig

    record = json.loads((bundled_model_dir() / "pretrain.json").read_text())
    # Recipe fields added after the bundled model was trained read at the value that was
    # its recipe (what the code did before they existed): the defaults must be these.
    from vlmagent.pretrain.recipe import PREDATES as added_since

    config = {**added_since["config"],
              **{k: v for k, v in record["config"].items() if k != "corpus_overrides"}}
    assert config == {k: v for k, v in dataclasses.asdict(PretrainConfig.bundled()).items()
                      if k != "corpus_overrides"}
    assert {**added_since["corpus"], **record["corpus"]} == dataclasses.asdict(CorpusConfig())
    from vlmagent.pretrain.recipe import stage_configs

    later = stage_configs(PretrainConfig.bundled())[1:]
    for stage, kept in zip(later, record.get("stages", []), strict=True):
        assert kept["corpus"] == dataclasses.asdict(CorpusConfig(**stage.corpus_overrides))
    assert record["critic"]["config"]["steps"] == PretrainConfig.bundled().critic_steps
    for name in ("adapter_config.json", "adapter_model.safetensors", "value_head.safetensors"):
        assert (bundled_model_dir() / "critic" / name).is_file(), name
