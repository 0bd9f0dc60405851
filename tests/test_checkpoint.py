"""Checkpoint directories: layout, round trip, atomic writes, one-line errors."""

import json

import numpy as np
import pytest
import torch

from vlmagent.agents.cnn import CNNAgent
from vlmagent.agents.random import RandomAgent
from vlmagent.checkpoint import (
    FORMAT_VERSION,
    INFO_FILE,
    STATE_FILE,
    atomic_directory,
    load_checkpoint,
    rebuild_agent,
    save_checkpoint,
)
from vlmagent.errors import VlmAgentError
from vlmagent.rundir import latest_checkpoint

ACTIONS = ["move forward", "pick up", "move left", "move right", "move back"]
META = {"env": "MiniGrid-Empty-5x5-v0", "env_options": {"image_size": 40}, "global_step": 128}


def obs(batch=4, size=40):
    rng = np.random.default_rng(3)
    return {"image": rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8),
            "text": ["t"] * batch}


def cnn(seed=0):
    torch.manual_seed(seed)
    return CNNAgent(ACTIONS, image_size=40, hidden_size=16)


def test_layout_and_info(tmp_path):
    agent = cnn()
    state = {"global_step": 128, "torch_rng": torch.get_rng_state(), "big": 2**100}
    path = save_checkpoint(tmp_path / "ck", agent, state, META)
    assert sorted(p.name for p in path.iterdir()) == ["model.safetensors", STATE_FILE, INFO_FILE]
    info = json.loads((path / INFO_FILE).read_text())
    assert info["format_version"] == FORMAT_VERSION
    assert info["env"] == META["env"] and info["env_options"] == META["env_options"]
    assert info["global_step"] == 128
    assert info["weight_files"] == ["model.safetensors"]
    assert info["agent"] == agent.describe()
    assert "package_version" in info
    loaded = load_checkpoint(path).trainer_state()  # weights_only=True
    assert loaded["big"] == 2**100 and torch.equal(loaded["torch_rng"], state["torch_rng"])
    # No temporary directories are left next to the checkpoint.
    assert [p.name for p in tmp_path.iterdir()] == ["ck"]


@pytest.mark.parametrize("make", [cnn, lambda: RandomAgent(ACTIONS)], ids=["cnn", "random"])
def test_rebuild_gives_identical_action_probabilities(tmp_path, make):
    agent = make()
    save_checkpoint(tmp_path / "ck", agent, None, META)
    torch.manual_seed(123)  # a different init, overwritten by the saved weights
    again = rebuild_agent(tmp_path / "ck")
    assert type(again) is type(agent) and again.describe() == agent.describe()
    assert torch.equal(again.action_probs(obs()), agent.action_probs(obs()))


def test_overwrite_replaces_the_old_checkpoint(tmp_path):
    save_checkpoint(tmp_path / "ck", cnn(0), None, META)
    newer = cnn(1)
    save_checkpoint(tmp_path / "ck", newer, None, {**META, "global_step": 256})
    assert load_checkpoint(tmp_path / "ck").global_step == 256
    assert torch.equal(rebuild_agent(tmp_path / "ck").action_probs(obs()), newer.action_probs(obs()))
    assert [p.name for p in tmp_path.iterdir()] == ["ck"]


def test_a_failed_save_leaves_the_old_checkpoint_intact(tmp_path):
    old = cnn(0)
    save_checkpoint(tmp_path / "ck", old, None, META)
    before = {p.name: p.read_bytes() for p in (tmp_path / "ck").iterdir()}
    # torch.save fails on a lambda after the weights were already written.
    with pytest.raises(Exception):  # noqa: B017 (pickling error type varies)
        save_checkpoint(tmp_path / "ck", cnn(1), {"oops": lambda: 0}, {**META, "global_step": 9})
    after = {p.name: p.read_bytes() for p in (tmp_path / "ck").iterdir()}
    assert after == before
    assert [p.name for p in tmp_path.iterdir()] == ["ck"]


def test_atomic_directory_never_shows_a_partial_target(tmp_path):
    target = tmp_path / "t"
    with pytest.raises(RuntimeError):
        with atomic_directory(target) as tmp:
            (tmp / "half").write_text("x")
            assert not target.exists()
            raise RuntimeError("crash")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    with atomic_directory(target) as tmp:
        (tmp / "whole").write_text("y")
    assert (target / "whole").read_text() == "y"


def one_line_error(path, match):
    with pytest.raises(VlmAgentError, match=match) as info:
        load_checkpoint(path)
    assert "\n" not in str(info.value)


def test_bad_checkpoints_are_one_line_errors(tmp_path):
    one_line_error(tmp_path / "nope", "does not exist")
    (tmp_path / "file").write_text("x")
    one_line_error(tmp_path / "file", "not a directory")
    empty = tmp_path / "empty"
    empty.mkdir()
    one_line_error(empty, "not a vlmagent checkpoint")

    good = save_checkpoint(tmp_path / "good", cnn(), None, META)
    info = json.loads((good / INFO_FILE).read_text())
    (good / INFO_FILE).write_text("{not json")
    one_line_error(good, "not valid JSON")
    (good / INFO_FILE).write_text("[1, 2]")
    one_line_error(good, "malformed")
    (good / INFO_FILE).write_text(json.dumps({**info, "format_version": 99}))
    one_line_error(good, "format version 99")
    (good / INFO_FILE).write_text(json.dumps({**info, "agent": {"kind": "cnn"}}))
    one_line_error(good, "malformed")
    (good / INFO_FILE).write_text(json.dumps(info))
    (good / "model.safetensors").unlink()
    one_line_error(good, "missing model.safetensors")


def test_rebuild_errors(tmp_path):
    path = save_checkpoint(tmp_path / "ck", cnn(), None, META)
    info = json.loads((path / INFO_FILE).read_text())
    with pytest.raises(VlmAgentError, match="no trainer_state.pt"):
        load_checkpoint(path).trainer_state()
    (path / STATE_FILE).write_bytes(b"garbage")
    with pytest.raises(VlmAgentError, match="cannot read"):
        load_checkpoint(path).trainer_state()
    (path / INFO_FILE).write_text(json.dumps({**info, "agent": {**info["agent"], "kind": "alien"}}))
    with pytest.raises(VlmAgentError, match="unknown agent kind 'alien'"):
        rebuild_agent(path)
    # Weights of a different architecture: a clear error, not a traceback.
    bad = {**info["agent"], "hidden_size": 8}
    (path / INFO_FILE).write_text(json.dumps({**info, "agent": bad}))
    with pytest.raises(VlmAgentError, match="cannot load CNN weights"):
        rebuild_agent(path)


def test_latest_checkpoint_picks_the_largest_resumable_step(tmp_path):
    run = tmp_path / "run"
    for step in (64, 192, 128):
        save_checkpoint(run / "checkpoints" / f"step-{step}", cnn(), {"s": step},
                        {**META, "global_step": step})
    save_checkpoint(run / "checkpoints" / "step-256", cnn(), None, {**META, "global_step": 256})
    best = latest_checkpoint(run)
    assert best.path.name == "step-192" and best.trainer_state() == {"s": 192}
    assert latest_checkpoint(run / "checkpoints" / "step-64").global_step == 64
    (tmp_path / "bare").mkdir()
    with pytest.raises(VlmAgentError, match="no resumable checkpoint"):
        latest_checkpoint(tmp_path / "bare")
    with pytest.raises(VlmAgentError, match="does not exist"):
        latest_checkpoint(tmp_path / "missing")
