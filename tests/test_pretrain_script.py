"""scripts/pretrain_tiny.py end to end on the --quick setting (seconds)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def test_pretrain_quick_writes_a_loadable_model(tmp_path) -> None:
    out = tmp_path / "model"
    res = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "pretrain_tiny.py"), "--out", str(out), "--quick",
         "--threads", "1"],
        capture_output=True, text=True, timeout=300,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads((out / "pretrain.json").read_text())
    losses = [h["loss"] for h in summary["history"]]
    assert len(losses) == 2 and all(np.isfinite(losses))
    assert summary["config"]["steps"] == 4

    # It loads through the normal --model path and scores actions as an agent.
    from vlmagent.agents import make_agent
    from vlmagent.envs import make_env

    agent = make_agent("vlm", env="fetch", model=str(out), lora_r=4)
    obs, _ = make_env("fetch").reset(seed=0)
    probs = agent.action_probs({"image": obs["image"][None], "text": [obs["text"]]})
    assert probs.shape == (1, 5) and abs(float(probs.sum()) - 1) < 1e-5


def test_pretraining_is_seeded(tmp_path) -> None:
    from vlmagent.pretrain.train import PretrainConfig, pretrain

    cfg = PretrainConfig(samples=64, steps=2, batch_size=8, hidden=64, layers=1, intermediate=128,
                         vocab_size=600, log_every=1)
    a = pretrain(cfg, tmp_path / "a", log=lambda s: None)
    b = pretrain(cfg, tmp_path / "b", log=lambda s: None)
    assert [h["loss"] for h in a["history"]] == [h["loss"] for h in b["history"]]
    assert (tmp_path / "a" / "model.safetensors").read_bytes() == \
        (tmp_path / "b" / "model.safetensors").read_bytes()
