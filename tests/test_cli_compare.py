"""`vlmagent compare`: the grid end to end on tiny settings, reuse/resume, and bad inputs."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from PIL import Image
from typer.testing import CliRunner

from vlmagent.cli import app
from vlmagent.ppo.trainer import TIMING_KEYS

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def metric_lines(run) -> list[dict]:
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


@pytest.mark.slow
def test_grid_end_to_end_reuse_and_restart(tmp_path, tiny_idefics_dir) -> None:
    grid = tmp_path / "grid"
    common = ["--env", "frozenlake", "--seeds", "2", "--image-size", "48", "--out", grid,
              "--model", tiny_idefics_dir, "--episodes", "3", "--json"]
    # The CNN preset's update is 1024 steps; the CPU VLM preset's is 256 (8 envs x 32).
    res = invoke("compare", *common, "--agents", "cnn,zeroshot,random", "--total-steps", "1024")
    assert res.exit_code == 0, res.output
    res = invoke("compare", *common, "--agents", "vlm", "--total-steps", "256")
    assert res.exit_code == 0, res.output
    result = json.loads(res.output.strip().splitlines()[-1])
    labels = set(result["envs"]["frozenlake"])
    assert labels == {"VLM-PPO", "VLM zero-shot", "CNN-PPO", "Random", "VLM-PPO (eval)",
                      "CNN-PPO (eval)"}
    # Each trained policy is evaluated on the episodes its seed's zero-shot cell played.
    for agent in ("vlm", "cnn"):
        ev = json.loads((grid / "frozenlake" / f"{agent}-eval-seed2" / "result.json").read_text())
        zs = json.loads((grid / "frozenlake" / "zeroshot-seed2" / "result.json").read_text())
        assert ev["kind"] == "eval" and ev["checkpoint"].endswith(f"{agent}-seed2/final")
        assert ev["seeds"] == zs["seeds"] and len(ev["returns"]) == 3
    with Image.open(grid / "compare.png") as im:
        assert im.size[0] > 100
    for row in result["table"]:
        assert row["seeds"] == 2

    # Everything is there: a rerun trains nothing and gives the same table.
    vlm1 = grid / "frozenlake" / "vlm-seed1"
    before = (vlm1 / "metrics.jsonl").stat().st_mtime_ns
    again = invoke("compare", *common, "--agents", "vlm,cnn,zeroshot,random", "--total-steps", "256")
    assert again.exit_code == 0, again.output
    assert (vlm1 / "metrics.jsonl").stat().st_mtime_ns == before
    assert json.loads(again.output.strip().splitlines()[-1])["table"] == result["table"]

    # A run that died before its final checkpoint is redone, and comes out the same.
    reference = metric_lines(vlm1)
    shutil.rmtree(vlm1 / "final")
    res = invoke("compare", *common, "--agents", "vlm", "--total-steps", "256")
    assert res.exit_code == 0, res.output
    assert metric_lines(vlm1) == reference
    assert (vlm1 / "final" / "vlmagent.json").is_file()

    # A trained run whose evaluation is missing is evaluated, not retrained.
    eval1 = grid / "frozenlake" / "vlm-eval-seed1" / "result.json"
    want = json.loads(eval1.read_text())
    eval1.unlink()
    before = (vlm1 / "metrics.jsonl").stat().st_mtime_ns
    res = invoke("compare", *common, "--agents", "vlm", "--total-steps", "256")
    assert res.exit_code == 0, res.output
    assert (vlm1 / "metrics.jsonl").stat().st_mtime_ns == before
    assert json.loads(eval1.read_text())["returns"] == want["returns"]

    # The same grid with another model (here: the model's folder with one more file, as a
    # retrained bundled model would differ) neither reuses nor resumes the VLM cells.
    made = json.loads((vlm1 / "config.json").read_text())["agent"]["model_fingerprint"]
    zs1 = json.loads((grid / "frozenlake" / "zeroshot-seed1" / "result.json").read_text())
    assert made and zs1["model_fingerprint"] == made
    other = tmp_path / "retrained"
    shutil.copytree(tiny_idefics_dir, other)
    (other / "notes.json").write_text("{}")
    shutil.rmtree(vlm1 / "final")  # a cell that would be resumed
    res = invoke("compare", *common[:-5], "--model", other, "--episodes", "3", "--json",
                 "--agents", "vlm,zeroshot", "--total-steps", "256")
    assert res.exit_code == 2 and "made with another model" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1
    assert (vlm1 / "metrics.jsonl").stat().st_mtime_ns == before and not (vlm1 / "final").exists()


def test_compare_existing_run_dirs_and_bad_inputs(tmp_path) -> None:
    res = invoke("compare")
    assert res.exit_code == 2 and "give run folders" in res.output
    res = invoke("compare", tmp_path)
    assert res.exit_code == 2 and "no runs" in res.output.lower()
    run = tmp_path / "r"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"env": "fetch", "agent": {"kind": "cnn"},
                                                  "seed": 1}))
    res = invoke("compare", run)
    assert res.exit_code == 2 and "metrics.jsonl" in res.output
    res = invoke("compare", "--env", "fetch", "--agents", "bogus", "--out", tmp_path / "g")
    assert res.exit_code == 2 and "unknown agents" in res.output


@pytest.mark.slow
def test_ctrl_c_stops_the_grid_at_the_interrupted_cell(tmp_path, default_sigint) -> None:
    grid = tmp_path / "grid"
    cmd = [sys.executable, "-m", "vlmagent", "compare", "--env", "frozenlake", "--agents",
           "cnn", "--seeds", "2", "--total-steps", "1000000", "--image-size", "48",
           "--out", str(grid), "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            preexec_fn=default_sigint)
    metrics = grid / "frozenlake" / "cnn-seed1" / "metrics.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (metrics.exists() and metrics.read_text().count("\n")):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    # Stopped at the interrupted cell: its checkpoint is there, seed 2 was not started,
    # nothing was evaluated.
    assert any((grid / "frozenlake" / "cnn-seed1" / "checkpoints").iterdir())
    assert not (grid / "frozenlake" / "cnn-seed2").exists()
    assert not (grid / "frozenlake" / "cnn-eval-seed1").exists()


@pytest.mark.slow
def test_a_grid_killed_without_warning_resumes_from_its_periodic_checkpoint(
        tmp_path, default_sigint) -> None:
    """SIGKILL (a machine going away) leaves no last checkpoint: the grid's train cells save
    one every 1/16 of their budget, and the rerun resumes there and ends as a clean run."""
    from vlmagent import grid

    args = ["--env", "frozenlake", "--agents", "cnn", "--seeds", "1", "--total-steps", "8192",
            "--image-size", "48", "--episodes", "2", "--json"]
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    proc = subprocess.Popen([sys.executable, "-m", "vlmagent", "compare", *args, "--out",
                             str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            preexec_fn=default_sigint)
    (cell,) = grid.plan(killed, ["frozenlake"], ["cnn"], 1)
    run = cell.path
    deadline = time.time() + 120
    while time.time() < deadline and cell.state() == "new":  # until a checkpoint is whole
        time.sleep(0.05)
    proc.kill()
    proc.communicate(timeout=60)
    assert not (run / "final").exists(), "the run ended before it could be killed"
    assert cell.state() == "resume"
    for out in (killed, clean):
        res = invoke("compare", *args, "--out", out)
        assert res.exit_code == 0, res.output
    assert metric_lines(run) == metric_lines(clean / "frozenlake" / "cnn-seed1")
    # Every 512 steps: after each 1024-step update but the last (that one is the final).
    saved = sorted(int(p.name.split("-")[1]) for p in (run / "checkpoints").iterdir())
    assert saved == list(range(1024, 8192, 1024))


def test_a_run_another_process_trains_is_left_to_it(tmp_path, monkeypatch) -> None:
    """Two grids on one folder share its cells: a train cell whose run folder's lock is held
    elsewhere is skipped (and its folder kept, also when it has no checkpoint yet), and
    compare says so with exit code 75 instead of comparing a grid that is not complete."""
    from vlmagent import grid
    from vlmagent.ppo.runio import RunLock

    out = tmp_path / "g"
    (cell,) = grid.plan(out, ["frozenlake"], ["cnn"], 1)
    lock = RunLock(cell.path).acquire()  # another open file: flock treats it as another holder
    try:
        (cell.path / "config.json").write_text("{}")  # started, no checkpoint yet
        assert RunLock(cell.path).holder() == str(os.getpid())
        assert cell.state() == "new"
        done = grid.run_grid(out, ["frozenlake"], ["cnn"], 1, total_steps=1024, episodes=2)
        assert [c.path for c in done.busy] == [cell.path] and done.interrupted is None
        # The look and the lock race: run_cell itself refuses to clear a live run's folder.
        real, looks = grid._holder, []

        def late_holder(c):  # run_grid's look misses the holder; run_cell's check sees it
            looks.append(c)
            return None if len(looks) == 1 else real(c)

        monkeypatch.setattr(grid, "_holder", late_holder)
        done = grid.run_grid(out, ["frozenlake"], ["cnn"], 1, total_steps=1024, episodes=2)
        assert [c.path for c in done.busy] == [cell.path]
        assert (cell.path / "config.json").read_text() == "{}"
        monkeypatch.undo()
        res = invoke("compare", "--env", "frozenlake", "--agents", "cnn", "--seeds", "1",
                     "--out", out, "--total-steps", "1024", "--episodes", "2")
        assert res.exit_code == 75, res.output
        assert "being trained by another process" in res.output
    finally:
        lock.release()
    assert RunLock(cell.path).holder() is None
    assert (cell.path / ".lock").read_text() == str(os.getpid())  # the look wrote nothing
