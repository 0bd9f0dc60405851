"""train -> eval through the CLI (tiny VLM and CNN), resume, Ctrl-C, dry runs, bad inputs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from PIL import Image
from typer.testing import CliRunner

from vlmagent.cli import app
from vlmagent.ppo.trainer import TIMING_KEYS

runner = CliRunner()
SMALL = ["--image-size", "48", "--num-envs", "2", "--num-steps", "16"]


def invoke(*args: str):
    res = runner.invoke(app, [str(a) for a in args])
    return res


@pytest.fixture(scope="module")
def vlm_run(tmp_path_factory, tiny_idefics_dir):
    out = tmp_path_factory.mktemp("vlm-run") / "run"
    res = invoke("train", "--env", "fetch", "--model", tiny_idefics_dir, "--total-steps", "64",
                 "--lora-r", "4", "--out", out, "--json", *SMALL)
    assert res.exit_code == 0, res.output
    return out, json.loads(res.output.strip().splitlines()[-1])


@pytest.mark.slow
def test_train_writes_the_run_layout(vlm_run) -> None:
    out, summary = vlm_run
    assert summary["status"] == "completed" and summary["global_step"] == 64
    config = json.loads((out / "config.json").read_text())
    assert config["env"] == "fetch" and config["ppo"]["total_steps"] == 64
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["global_step"] for m in lines] == [32, 64]
    for key in ("global_step", "episodes", "mean_return", "std_return", "success_rate",
                "mean_length", "policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac",
                "explained_variance", "sps", "lr"):
        assert key in lines[-1]
    final = out / "final"
    for name in ("adapter_config.json", "adapter_model.safetensors", "value_head.safetensors",
                 "vlmagent.json", "trainer_state.pt"):
        assert (final / name).is_file(), name


@pytest.mark.slow
def test_train_ends_comparing_the_final_policy_with_zero_shot(vlm_run) -> None:
    out, summary = vlm_run
    held = summary["heldout"]
    saved = json.loads((out / "heldout.json").read_text())
    assert saved["summary"] == held["summary"]
    assert held["baseline"] == "zero-shot" and held["final"]["episodes"] == 20
    assert held["final"]["seeds"] == held["start"]["seeds"]  # the same held-out episodes
    diff = held["final"]["mean_return"] - held["start"]["mean_return"]
    assert held["diff"]["mean_diff"] == pytest.approx(diff)
    assert held["summary"] == (
        f"final policy {held['final']['mean_return']:.2f} vs zero-shot "
        f"{held['start']['mean_return']:.2f} on 20 held-out episodes ({diff:+.2f})")


@pytest.mark.slow
def test_eval_rebuilds_the_trained_agent(vlm_run, tmp_path) -> None:
    out, _ = vlm_run
    res = invoke("eval", "--checkpoint", out / "final", "--episodes", "2", "--json",
                 "--out", tmp_path / "ev")
    assert res.exit_code == 0, res.output
    row = json.loads(res.output.strip().splitlines()[-1])
    assert row["kind"] == "eval" and row["env"] == "fetch" and row["agent"] == "vlm"
    assert row["episodes"] == 2 and row["global_step"] == 64
    # The same numbers as evaluating the rebuilt agent directly.
    from vlmagent.evaluate import evaluate
    from vlmagent.runs import load_for_eval

    agent, info = load_for_eval(out)
    stats = evaluate(agent, "fetch", episodes=2, seed=0, env_options=info["env_options"])
    assert row["returns"] == stats.returns
    assert json.loads((tmp_path / "ev" / "result.json").read_text()) == row


@pytest.mark.slow
def test_config_json_holds_each_setting_once(vlm_run, tmp_path) -> None:
    import shutil

    out, _ = vlm_run
    config = json.loads((out / "config.json").read_text())
    agent = config["agent"]
    assert agent["config"]["lora_r"] == 4 and agent["config"]["detach_value"] is True
    assert not set(agent) & set(agent["config"]) - {"model"}
    assert agent["model"] == str(Path(agent["config"]["model"]).resolve())
    # A checkpoint written when the description repeated its config keys still loads.
    old = tmp_path / "old"
    shutil.copytree(out / "final", old)
    info = json.loads((old / "vlmagent.json").read_text())
    info["agent"] = {**info["agent"]["config"], **info["agent"]}
    (old / "vlmagent.json").write_text(json.dumps(info))
    res = invoke("eval", "--checkpoint", old, "--episodes", "1", "--json", "--out", tmp_path / "e")
    assert res.exit_code == 0, res.output
    assert json.loads(res.output.strip().splitlines()[-1])["model"] == agent["model"]


@pytest.mark.slow
def test_eval_gif(vlm_run, tmp_path) -> None:
    out, _ = vlm_run
    gif = tmp_path / "episode.gif"
    res = invoke("eval", "--checkpoint", out, "--episodes", "1", "--gif", gif, "--greedy",
                 "--out", tmp_path / "ev")
    assert res.exit_code == 0, res.output
    with Image.open(gif) as im:
        assert im.n_frames >= 2
        assert im.size[0] > 48  # the frame plus the probability panel


@pytest.mark.slow
def test_resume_extends_a_run_like_an_uninterrupted_one(tiny_idefics_dir, tmp_path) -> None:
    common = ["--env", "frozenlake", "--agent", "cnn", "--cnn-image-size", "40", *SMALL,
              "--json", "--no-anneal-lr"]
    assert invoke("train", *common, "--total-steps", "64", "--out", tmp_path / "a").exit_code == 0
    res = invoke("train", "--resume", tmp_path / "a", "--total-steps", "96", "--json")
    assert res.exit_code == 0, res.output
    assert invoke("train", *common, "--total-steps", "96", "--out", tmp_path / "b").exit_code == 0

    def lines(run: Path) -> list[dict]:
        rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]

    assert lines(tmp_path / "a") == lines(tmp_path / "b")
    assert len(lines(tmp_path / "a")) == 3


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_saves_a_checkpoint_and_says_how_to_resume(tmp_path, default_sigint, sig) -> None:
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "vlmagent", "train", "--env", "frozenlake", "--agent", "cnn",
         "--cnn-image-size", "40", *SMALL, "--total-steps", "1000000", "--out", str(out),
         "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        preexec_fn=default_sigint,
    )
    deadline = time.time() + 120
    while time.time() < deadline:
        metrics = out / "metrics.jsonl"
        if metrics.exists() and metrics.read_text().count("\n") >= 2:
            break
        time.sleep(0.2)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["status"] == "interrupted"
    assert "Traceback" not in stderr
    ckpt = Path(summary["checkpoint"])
    assert (ckpt / "trainer_state.pt").is_file() and (ckpt / "model.safetensors").is_file()
    res = invoke("train", "--resume", out, "--total-steps", str(summary["global_step"] + 32),
                 "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.output.strip().splitlines()[-1])["status"] == "completed"


def test_train_dry_run_on_a_config_only_directory(tiny_idefics_dir, tmp_path) -> None:
    only = tmp_path / "cfg"
    only.mkdir()
    (only / "config.json").write_text((tiny_idefics_dir / "config.json").read_text())
    res = invoke("train", "--env", "fetch", "--model", only, "--dry-run", "--json")
    assert res.exit_code == 0, res.output
    report = json.loads(res.output)
    assert {"family", "total_params", "trainable_params", "lora_params", "value_head_params",
            "weight_bytes"} <= set(report)
    assert report["family"] == "idefics" and report["lora_params"] > 0
    cnn = json.loads(invoke("train", "--agent", "cnn", "--dry-run", "--json").output)
    assert cnn["family"] == "cnn" and cnn["trainable_params"] == cnn["total_params"] > 0


def _one_error_line(res, needle: str) -> None:
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], res.output
    assert "Traceback" not in res.output


@pytest.mark.slow
def test_eval_bad_checkpoints(vlm_run, tmp_path) -> None:
    import shutil

    out, _ = vlm_run
    _one_error_line(invoke("eval", "--checkpoint", tmp_path / "missing"), "does not exist")
    empty = tmp_path / "empty"
    empty.mkdir()
    _one_error_line(invoke("eval", "--checkpoint", empty), "checkpoint")

    broken = tmp_path / "broken"
    shutil.copytree(out / "final", broken)
    (broken / "vlmagent.json").write_text("{not json")
    _one_error_line(invoke("eval", "--checkpoint", broken), "vlmagent.json")

    future = tmp_path / "future"
    shutil.copytree(out / "final", future)
    info = json.loads((future / "vlmagent.json").read_text())
    info["format_version"] = 99
    (future / "vlmagent.json").write_text(json.dumps(info))
    _one_error_line(invoke("eval", "--checkpoint", future), "format")

    no_weights = tmp_path / "no-weights"
    shutil.copytree(out / "final", no_weights)
    (no_weights / "value_head.safetensors").unlink()
    _one_error_line(invoke("eval", "--checkpoint", no_weights), "value_head.safetensors")

    lost_base = tmp_path / "lost-base"
    shutil.copytree(out / "final", lost_base)
    info = json.loads((lost_base / "vlmagent.json").read_text())
    info["agent"]["config"]["model"] = str(tmp_path / "gone-model")
    (lost_base / "vlmagent.json").write_text(json.dumps(info))
    _one_error_line(invoke("eval", "--checkpoint", lost_base), "gone-model")


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--agent", "bogus"], "--agent"),
        (["--preset", "bogus"], "preset"),
        (["--resume", "/nonexistent/run"], "does not exist"),
        (["--env", "nope"], "unknown env"),
        (["--agent", "cnn", "--total-steps", "4"], "less than one update"),
        (["--agent", "cnn", "--lr", "-1"], "lr"),
        (["--agent", "cnn", "--lr", "nan"], "lr must be a finite number"),
        (["--value-lr", "inf"], "value_lr must be a finite number"),
        (["--lora-alpha", "nan"], "lora_alpha must be a positive number"),
        (["--lora-dropout", "1.5"], "lora_dropout must be in [0, 1)"),
    ],
)
def test_train_bad_inputs(args, needle, tmp_path) -> None:
    _one_error_line(invoke("train", *args, "--out", tmp_path / "r"), needle)


@pytest.mark.slow
def test_train_refuses_to_overwrite_a_run(vlm_run) -> None:
    out, _ = vlm_run
    _one_error_line(invoke("train", "--env", "fetch", "--agent", "cnn", "--out", out), "--resume")


def test_train_with_the_progress_display(tmp_path) -> None:
    res = invoke("train", "--env", "frozenlake", "--agent", "cnn", "--cnn-image-size", "40",
                 *SMALL, "--total-steps", "64", "--out", tmp_path / "run")
    assert res.exit_code == 0, res.output
    assert "trained 64 steps" in res.output
    assert "vlmagent eval --checkpoint" in res.output
    assert "held-out episodes" in res.output and " vs random " in res.output


@pytest.mark.slow
def test_accelerate_launch_two_processes_through_the_cli(tmp_path) -> None:
    import shutil

    launcher = shutil.which("accelerate", path=os.path.dirname(sys.executable))
    assert launcher, "accelerate's launcher is installed with the package"
    out = tmp_path / "run"
    res = subprocess.run(
        [launcher, "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
         "--mixed_precision", "no", "--dynamo_backend", "no", "-m", "vlmagent", "train",
         "--env", "frozenlake", "--agent", "cnn", "--cnn-image-size", "40", *SMALL,
         "--total-steps", "128", "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    summaries = [json.loads(x) for x in res.stdout.splitlines() if x.startswith("{")]
    assert len(summaries) == 1 and summaries[0]["status"] == "completed"
    # 2 processes x 2 envs x 16 steps = 64 steps per update: 2 updates, logged once each.
    steps = [json.loads(x)["global_step"] for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [64, 128]
    config = json.loads((out / "config.json").read_text())
    assert config["world_size"] == 2
