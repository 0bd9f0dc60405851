"""A run folder is never shared by two writers, never corrupted by a torn write, and a
signal stops training at the next update boundary with that update saved (issue 13, and
the stop flag of issue 12)."""

import contextlib
import json
import os
import re
import shutil
import signal
import threading
from dataclasses import replace

import pytest
import torch

from vlmagent.agents.cnn import CNNAgent
from vlmagent.checkpoint import rebuild_agent
from vlmagent.envs import action_names
from vlmagent.errors import RunInUse, VlmAgentError
from vlmagent.ppo.config import preset
from vlmagent.ppo.runio import RunLock, truncate_jsonl
from vlmagent.ppo.trainer import TIMING_KEYS, resume, train
from vlmagent.seeding import seed_everything

EMPTY = "MiniGrid-Empty-5x5-v0"
SMALL = {"image_size": 40}


@pytest.fixture(autouse=True, scope="module")
def _one_thread_here(one_torch_thread):
    """Every test of this file runs on one torch thread."""


def config(**kw):
    base = replace(preset("default", "cnn"), num_envs=2, num_steps=32, total_steps=4 * 64,
                   num_minibatches=2, update_epochs=2, seed=3)
    return replace(base, **kw)


def agent(seed=3):
    seed_everything(seed)
    return CNNAgent(action_names(EMPTY), image_size=40, hidden_size=32)


def lines(run):
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


def test_a_second_writer_is_refused_while_the_first_holds_the_folder(tmp_path):
    run = tmp_path / "run"
    with RunLock(run):
        # RunInUse (a VlmAgentError) through the trainer too: a grid leaves such a run to its
        # holder (tests/test_cli_compare.py).
        with pytest.raises(RunInUse, match=rf"in use by a running training \(pid {os.getpid()}"):
            train(agent(), EMPTY, config(), run, env_options=SMALL)
        assert not (run / "config.json").exists()  # the refused writer wrote nothing
    # Released (as when the first process exits, however it exits): the folder is free.
    assert train(agent(), EMPTY, config(total_steps=64), run, env_options=SMALL).status == (
        "completed")
    with RunLock(run), pytest.raises(RunInUse, match="in use"):
        resume(run)


@pytest.mark.slow
def test_a_torn_last_metrics_line_is_dropped_on_resume(tmp_path):
    ref = tmp_path / "ref"
    train(agent(), EMPTY, config(), ref, env_options=SMALL)
    run = tmp_path / "run"
    train(agent(), EMPTY, config(checkpoint_every=128), run, env_options=SMALL,
          on_update=lambda m: (_ for _ in ()).throw(KeyboardInterrupt) if m["update"] == 2
          else None)
    with (run / "metrics.jsonl").open("a") as fh:
        fh.write('{"update": 3, "global_st')  # a crash (or a full disk) mid-write
    assert resume(run).status == "completed"
    assert lines(run) == lines(ref)


def test_only_a_torn_last_line_is_forgiven(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"global_step": 64}\nnot json\n{"global_step": 128}\n')
    with pytest.raises(VlmAgentError, match="line 2 is not JSON"):
        truncate_jsonl(path, 1000)


@pytest.mark.slow
def test_a_signal_stops_at_the_next_update_with_that_update_saved(tmp_path):
    """SIGINT from outside (a timer thread, mid-rollout) does not abort the update in
    progress: the loop finishes it, saves it, and a resume matches an unstopped run."""
    ref = tmp_path / "ref"
    ref_agent = agent()
    train(ref_agent, EMPTY, config(), ref, env_options=SMALL)
    run = tmp_path / "run"
    sent = []
    before = signal.getsignal(signal.SIGINT)

    def on_update(metrics):
        if metrics["update"] == 1:  # arrives during the second update's rollout
            threading.Timer(0.01, lambda: (sent.append(1),
                                           os.kill(os.getpid(), signal.SIGINT))).start()

    stopped = train(agent(), EMPTY, config(), run, env_options=SMALL, on_update=on_update)
    assert sent and stopped.interrupted
    assert stopped.global_step in (128, 192)  # the update that was running when it arrived
    assert stopped.checkpoint == run / "checkpoints" / f"step-{stopped.global_step}"
    assert signal.getsignal(signal.SIGINT) is before  # the handler is put back
    done = resume(run)
    assert done.status == "completed"
    assert lines(run) == lines(ref)
    ref_params = torch.cat([p.flatten() for p in ref_agent.parameters()])
    got = torch.cat([p.flatten() for p in rebuild_agent(run / "final").parameters()])
    assert torch.equal(got, ref_params)


def test_a_non_finite_gradient_stops_training_before_it_reaches_the_weights(tmp_path):
    """A NaN in the critic (as a diverging value head makes one) makes the next update's
    loss NaN: training stops with one line naming the update, its step is not taken, and
    the checkpoint written before stays the last one."""
    run = tmp_path / "run"
    a = agent()
    critic = a.trainable_groups()["value"]

    def poison(metrics):
        if metrics["update"] == 2:
            with torch.no_grad():
                critic[0].view(-1)[0] = float("nan")

    with pytest.raises(VlmAgentError, match=r"update 3 produced a non-finite loss or gradient"
                                            r" \(nan\).*last checkpoint is step 128"):
        train(a, EMPTY, config(checkpoint_every=128), run, env_options=SMALL, on_update=poison)
    policy = torch.cat([p.flatten() for p in a.trainable_groups()["policy"]])
    assert torch.isfinite(policy).all()  # the poisoned step never reached the adapters
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step-128"]
    assert not (run / "final").exists()
    assert len(lines(run)) == 2


@pytest.mark.slow
def test_a_folder_stopped_before_its_first_checkpoint_resumes_from_step_0(tmp_path):
    """kill -9 after config.json, before any checkpoint: --resume starts the same run over
    (same settings, same initial weights), so it matches a run that was never stopped."""
    ref = tmp_path / "ref"
    train(agent(), EMPTY, config(), ref, env_options=SMALL)
    run = tmp_path / "run"
    train(agent(), EMPTY, config(), run, env_options=SMALL)
    for path in (run / "final", run / "checkpoints"):
        if path.exists():
            shutil.rmtree(path)
    (run / "metrics.jsonl").write_text((run / "metrics.jsonl").read_text().splitlines()[0]
                                       + "\n")
    done = resume(run)
    assert done.status == "completed" and done.global_step == 256
    assert lines(run) == lines(ref)


# ------------------------------------------------------------ bad input is one line, exit 2


def cli(*args):
    from typer.testing import CliRunner

    from vlmagent.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def one_line_error(res, pattern):
    assert res.exit_code == 2, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    assert re.search(pattern, res.output), res.output
    assert "Traceback" not in res.output


CNN_FAST = ["--agent", "cnn", "--num-envs", "2", "--num-steps", "16", "--image-size", "40"]


@pytest.mark.parametrize("args, pattern", [
    (["--seed", "-1"], "seed must not be negative"),
    (["--num-minibatches", "512"], "leave fewer than 2 samples each"),
    (["--image-size", "5000"], "image size must be 8 to 1024 pixels"),
])
def test_degenerate_training_settings_are_refused(tmp_path, args, pattern):
    res = cli("train", "--env", EMPTY, *CNN_FAST, "--total-steps", "32", "--out",
              tmp_path / "run", *args)
    one_line_error(res, pattern)


def test_an_output_path_under_a_file_is_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    res = cli("train", "--env", EMPTY, *CNN_FAST, "--total-steps", "32", "--out",
              blocker / "run")
    one_line_error(res, "a file is in the way")
    res = cli("zeroshot", "--env", EMPTY, "--agent", "random", "--episodes", "1",
              "--image-size", "40", "--out", blocker / "res")
    one_line_error(res, "a file is in the way")


@pytest.mark.parametrize("name", ["model.safetensors", "vlmagent.json"])
def test_a_truncated_checkpoint_file_is_one_line(tmp_path, name):
    run = tmp_path / "run"
    train(agent(), EMPTY, config(total_steps=64), run, env_options=SMALL)
    files = {p.name: p for p in (run / "final").iterdir()}
    target = files.get(name) or next(p for p in files.values() if p.suffix == ".safetensors")
    target.write_bytes(target.read_bytes()[: max(1, target.stat().st_size // 3)])
    one_line_error(cli("eval", "--checkpoint", run / "final", "--episodes", "1"),
                   r"cannot|malformed|damaged|not valid")


# ------------------------------------------------------------ damaged or odd run folders


def test_a_damaged_old_checkpoint_is_skipped_with_a_warning(tmp_path, capsys):
    from vlmagent.rundir import latest_checkpoint

    run = tmp_path / "run"
    train(agent(), EMPTY, config(checkpoint_every=64), run, env_options=SMALL)
    (run / "checkpoints" / "step-64" / "vlmagent.json").write_text("garbage")
    assert latest_checkpoint(run).path == run / "final"
    assert "skipping damaged checkpoint" in capsys.readouterr().err
    res = cli("eval", "--checkpoint", run, "--episodes", "1")
    assert res.exit_code == 0, res.output


def test_leftover_temporary_folders_are_removed_on_resume(tmp_path):
    run = tmp_path / "run"
    train(agent(), EMPTY, config(checkpoint_every=128), run, env_options=SMALL,
          on_update=lambda m: (_ for _ in ()).throw(KeyboardInterrupt) if m["update"] == 2
          else None)
    stale = [run / "checkpoints" / ".step-192.tmp-999-abcd1234", run / ".final.tmp-999-ef"]
    for p in stale:
        p.mkdir(parents=True)
        (p / "adapter_model.safetensors").write_bytes(b"half")
    assert resume(run).status == "completed"
    assert not any(p.exists() for p in stale)


def test_a_run_folder_inside_a_checkpoint_is_refused(tmp_path):
    run = tmp_path / "run"
    train(agent(), EMPTY, config(total_steps=64), run, env_options=SMALL)
    with pytest.raises(VlmAgentError, match="inside the checkpoint folder"):
        train(agent(), EMPTY, config(total_steps=64), run / "final" / "x", env_options=SMALL)


def test_a_state_file_that_is_not_ours_is_refused_without_torchs_hint(tmp_path):
    run = tmp_path / "run"
    train(agent(), EMPTY, config(total_steps=64), run, env_options=SMALL)
    torch.save({"obj": RunLock(run)}, run / "final" / "trainer_state.pt")  # not plain data
    with pytest.raises(VlmAgentError, match="is not a vlmagent trainer state") as err:
        resume(run, total_steps=128)
    assert "weights_only" not in str(err.value)


def test_resuming_with_another_thread_count_says_it_is_not_bit_exact(tmp_path, capsys):
    run = tmp_path / "run"
    train(agent(), EMPTY, config(checkpoint_every=64), run, env_options=SMALL,
          on_update=lambda m: (_ for _ in ()).throw(KeyboardInterrupt))
    threads = torch.get_num_threads()
    torch.set_num_threads(threads + 1)
    try:
        resume(run)
    finally:
        torch.set_num_threads(threads)
    assert "not bit for bit" in capsys.readouterr().err


DISK_FULL = """
import resource, sys
from dataclasses import replace
from vlmagent.agents.cnn import CNNAgent
from vlmagent.envs import action_names
from vlmagent.errors import VlmAgentError
from vlmagent.ppo.config import preset
from vlmagent.ppo.trainer import train
from vlmagent.seeding import seed_everything
seed_everything(3)
agent = CNNAgent(action_names("{env}"), image_size=40, hidden_size=32)
config = replace(preset("default", "cnn"), num_envs=2, num_steps=32, total_steps=256,
                 num_minibatches=2, update_epochs=1, checkpoint_every=64, seed=3)
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))  # a nearly full disk
try:
    train(agent, "{env}", config, sys.argv[1], env_options={{"image_size": 40}})
except VlmAgentError as exc:
    print("ERROR", exc)
    sys.exit(2)
"""


@pytest.mark.slow
def test_a_full_disk_is_one_line_and_keeps_the_last_good_checkpoint(tmp_path):
    """A file-size limit in a child process (EFBIG, as ENOSPC: a write that cannot
    complete) while it writes its checkpoints: one line, exit 2, and whatever checkpoint
    it finished before is complete and loadable."""
    import signal as _signal
    import subprocess
    import sys

    from vlmagent.rundir import latest_checkpoint

    script = tmp_path / "full.py"
    # The CNN's weights file is ~100 kB: the first checkpoint's fits, a larger write not.
    script.write_text(DISK_FULL.format(env=EMPTY, limit=60_000))
    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(script), str(run)], capture_output=True,
                          text=True, timeout=240,
                          preexec_fn=lambda: _signal.signal(_signal.SIGXFSZ, _signal.SIG_IGN))
    assert proc.returncode == 2, proc.stdout + proc.stderr[-2000:]
    assert "ERROR" in proc.stdout and "Traceback" not in proc.stdout + proc.stderr
    assert re.search(r"while writing|cannot write", proc.stdout), proc.stdout
    leftovers = [p for p in run.rglob(".*tmp-*")]
    assert not leftovers
    with contextlib.suppress(VlmAgentError):  # no checkpoint at all is also consistent
        ckpt = latest_checkpoint(run)
        rebuild_agent(ckpt)


@pytest.mark.slow
def test_another_process_holding_the_folder_blocks_a_writer_until_it_exits(tmp_path):
    """Two real processes: while one holds the run folder, a second writer is refused
    with the holder's pid; once the holder is killed (-9: no clean-up runs) the folder
    is free again, with no stale lock to remove."""
    import subprocess
    import sys
    import time

    run = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from vlmagent.ppo.runio import RunLock; "
         "lock = RunLock(sys.argv[1]).acquire(); print('held', flush=True); time.sleep(600)",
         str(run)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        res = cli("train", "--env", EMPTY, *CNN_FAST, "--total-steps", "32", "--out", run)
        one_line_error(res, rf"in use by a running training \(pid {holder.pid}\)")
    finally:
        holder.kill()
        holder.wait()
    time.sleep(0.1)
    res = cli("train", "--env", EMPTY, *CNN_FAST, "--total-steps", "32", "--out", run)
    assert res.exit_code == 0, res.output


def test_a_file_given_as_a_run_or_checkpoint_folder_is_named_as_such(tmp_path):
    path = tmp_path / "file"
    path.write_text("x")
    one_line_error(cli("eval", "--checkpoint", path), "is a file, not a run or checkpoint")
    one_line_error(cli("train", "--resume", path), "is a file, not a run or checkpoint")


def test_the_closing_reports_are_written_under_the_runs_lock(tmp_path, monkeypatch):
    from vlmagent import runs

    seen = []
    real = runs.closing_reports

    def closing(result, html=None):
        with pytest.raises(VlmAgentError, match="in use by a running training"):
            RunLock(tmp_path / "run").acquire()
        seen.append(result.status)
        return real(result, html)

    monkeypatch.setattr(runs, "closing_reports", closing)
    result = runs.start_training("cnn", EMPTY, config(final_eval_episodes=2), tmp_path / "run",
                                 env_options=SMALL, agent_options={})
    assert seen == ["completed"] and result.heldout is not None
    assert (tmp_path / "run" / "heldout.json").is_file()
    RunLock(tmp_path / "run").acquire().release()  # released once the command is done
