"""What a training run writes and how it stops: the run folder's lock, its files, its
checkpoints, and the stop signals. Where each file goes is :class:`~vlmagent.rundir.RunDir`'s.

- :class:`RunLock`: one writer per run folder (an OS lock on its lock file, released when
  the process ends however it ends, so a dead process never leaves a stale lock).
- :class:`RunWriter`: the run's config, metrics and evaluation lines, and TensorBoard.
- :class:`Checkpoints`: the agent's checkpoints with the trainer state that makes a resume
  exact.
- :class:`StopSignals`: SIGINT / SIGTERM set a flag that the loop reads between updates;
  the run then saves its last finished update. A second signal stops at once.
- :func:`sigterm_as_ctrl_c`: outside that loop SIGTERM is Ctrl-C too (the CLI's entry point
  installs it; a command stopped by either prints one line and exits 130).

Light to import (torch inside the functions that need it): the CLI's entry point imports
this module before every command, ``vlmagent --help`` included.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from safetensors import SafetensorError

from vlmagent.checkpoint import save_checkpoint
from vlmagent.errors import RunInUse, VlmAgentError
from vlmagent.fileio import json_safe, write_error, write_text_atomic
from vlmagent.provenance import provenance
from vlmagent.rundir import RunDir

STATE_VERSION = 1


class RunLock:
    """An exclusive lock on a run folder, held until :meth:`release` or process exit.

    ``flock`` locks belong to the open file: the kernel drops them when the process dies
    (also on ``kill -9``), so there is no stale lock to clean up. The holder's pid is
    written into the file for the message the next writer gets.
    """

    def __init__(self, run_dir: RunDir | Path) -> None:
        self.path = (run_dir if isinstance(run_dir, RunDir) else RunDir(run_dir)).lock
        self._fh: Any = None

    def acquire(self) -> RunLock:
        try:
            import fcntl
        except ImportError:  # pragma: no cover  (not POSIX: no lock)
            return self
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except (NotADirectoryError, FileExistsError):
            raise VlmAgentError(f"cannot create run folder {self.path.parent}: a file is in "
                                "the way") from None
        except OSError as exc:
            raise VlmAgentError(f"cannot create run folder {self.path.parent}: "
                                f"{exc.strerror}") from None
        fh = self.path.open("a+")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            fh.close()
            raise RunInUse(
                f"{self.path.parent} is in use by a running training (pid {holder}); "
                "wait for it to finish or pick another --out"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        self._fh = fh
        return self

    def holder(self) -> str | None:
        """The pid (as written) of another live process holding the lock, else None.
        Takes and writes nothing: a free lock is tried and let go at once."""
        try:
            import fcntl
        except ImportError:  # pragma: no cover  (not POSIX: no lock)
            return None
        if not self.path.is_file():
            return None
        with self.path.open("r") as fh:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return fh.read().strip() or "another process"
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
        return None

    def release(self) -> None:
        if self._fh is not None:
            self._fh.close()  # closing drops the flock
            self._fh = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


def truncate_jsonl(path: Path, max_step: int) -> None:
    """Drop the lines written after ``max_step`` (a resumed run rewrites them), and a torn
    last line (a crash or a full disk in the middle of a write)."""
    if not path.exists():
        return
    kept = []
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break  # torn by an interrupted write: the update is redone on resume
            raise VlmAgentError(
                f"{path} line {i + 1} is not JSON; the run folder is damaged"
            ) from None
        if row.get("global_step", 0) <= max_step:
            kept.append(line)
    write_text_atomic(path, "".join(line + "\n" for line in kept))


class RunWriter:
    """The run folder's log files, written by the main process only.

    The run's config once, then one metrics line per update and one evaluation line per
    periodic evaluation (lines past ``start_step`` from an
    earlier attempt are dropped first), mirrored to TensorBoard when asked.
    """

    def __init__(self, run_dir: RunDir, run_config: dict[str, Any], *, start_step: int,
                 tensorboard: bool, tb_tags: dict[str, str], enabled: bool = True) -> None:
        self.run_dir = run_dir
        self.metrics_path = run_dir.metrics
        self.eval_path = run_dir.evals
        self.enabled = enabled
        self.tb_tags = tb_tags
        self._tb = None
        if not enabled:
            return
        run_dir.root.mkdir(parents=True, exist_ok=True)
        config_path = run_dir.config
        run_config = {**run_config, "provenance": provenance()}
        if start_step > 0 and config_path.is_file():
            # A resume: the run's origin stays; each resume is added to it.
            with contextlib.suppress(json.JSONDecodeError, OSError, AttributeError):
                first = json.loads(config_path.read_text()).get("provenance")
                if isinstance(first, dict):
                    resumes = [*first.pop("resumes", []),
                               {**run_config["provenance"], "from_step": start_step}]
                    run_config["provenance"] = {**first, "resumes": resumes}
        write_text_atomic(config_path, json.dumps(json_safe(run_config), indent=2) + "\n")
        truncate_jsonl(self.metrics_path, start_step)
        truncate_jsonl(self.eval_path, start_step)
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise VlmAgentError(
                    "--tensorboard needs the tensorboard package (pip install tensorboard)"
                ) from None
            self._tb = SummaryWriter(str(run_dir.tensorboard),
                                     purge_step=start_step or None)

    def metrics(self, row: dict[str, Any]) -> None:
        """Append one update's metrics (already JSON-safe)."""
        if not self.enabled:
            return
        _append_line(self.metrics_path, row)
        if self._tb is not None:
            for key, tag in self.tb_tags.items():
                if row.get(key) is not None:
                    self._tb.add_scalar(tag, row[key], row["global_step"])

    def evaluation(self, global_step: int, stats: dict[str, Any]) -> None:
        """Append one periodic evaluation (``EvalStats.to_dict()``)."""
        if not self.enabled:
            return
        _append_line(self.eval_path, json_safe({"global_step": global_step, **stats}))
        if self._tb is not None:
            self._tb.add_scalar("eval/mean_return", stats["mean_return"], global_step)
            self._tb.add_scalar("eval/success_rate", stats["success_rate"], global_step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None


def _append_line(path: Path, row: dict[str, Any]) -> None:
    line = json.dumps(row) + "\n"
    try:
        with path.open("a") as fh:
            fh.write(line)
    except OSError as exc:
        raise write_error(exc, path) from None


class Checkpoints:
    """Writes the run's checkpoints (main process): agent weights plus the trainer state
    (optimizer, scheduler, counters, every process's RNGs and envs) for an exact resume."""

    def __init__(self, agent: Any, meta: dict[str, Any], world: int) -> None:
        self.agent = agent
        self.meta = meta
        self.world = world

    def save(self, path: Path, counters: dict[str, int], optimizer: Any, scheduler: Any,
             rank_states: list[dict[str, Any]]) -> Path:
        import torch

        state = {
            "version": STATE_VERSION,
            **counters,
            "world_size": self.world,
            # Bit-exact resume holds at the same thread count and device (ppo.run).
            "torch_threads": torch.get_num_threads(),
            "device": str(self.agent.device),
            "optimizer": optimizer.state_dict() if optimizer is not None else None,
            "scheduler": scheduler.state_dict() if scheduler is not None else None,
            "ranks": rank_states,
        }
        try:
            return save_checkpoint(path, self.agent, state,
                                   {**self.meta, "global_step": counters["global_step"]})
        except (OSError, RuntimeError, SafetensorError) as exc:
            if _disk_full(exc):
                raise VlmAgentError(
                    f"no space left on device while writing checkpoint {path}; "
                    "the previous checkpoints are intact"
                ) from None
            if isinstance(exc, OSError) or "I/O error" in str(exc):
                raise VlmAgentError(
                    f"cannot write checkpoint {path}: {str(exc).strip().splitlines()[0]}; "
                    "the previous checkpoints are intact"
                ) from None
            raise


def _disk_full(exc: BaseException) -> bool:
    """ENOSPC, or EFBIG (a file-size limit: the same for a writer), from any layer."""
    import errno

    text = str(exc)
    return (getattr(exc, "errno", None) in (errno.ENOSPC, errno.EFBIG)
            or "No space left" in text or "File too large" in text)


class StopSignals:
    """While active (a ``with`` block in the main thread), SIGINT and SIGTERM request a
    stop instead of raising: the loop finishes the update it is in, saves it and returns
    ``"interrupted"``. A second signal raises KeyboardInterrupt at once (the update in
    progress is lost; the last checkpoint stays). Elsewhere (not the main thread) the
    handlers are not installed and the signals behave as before.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, quiet: bool = False) -> None:
        self.requested = False
        self.quiet = quiet
        self._old: dict[int, Any] = {}

    def request(self) -> None:
        self.requested = True

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        if not self.quiet:
            name = signal.Signals(signum).name
            print(f"{name}: stopping after the current update (again to stop at once)",
                  file=sys.stderr, flush=True)

    def agreed(self, world: int) -> bool:
        """Whether any process was asked to stop (every process calls this together)."""
        from vlmagent.ppo.distributed import any_process

        return any_process(self.requested, world)

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()


def sigterm_as_ctrl_c() -> None:
    """For the rest of the process, SIGTERM (``kill``, a cluster scheduler's preemption)
    does what Ctrl-C does: it raises KeyboardInterrupt (Python's own SIGINT handler), and
    inside a :class:`StopSignals` block it requests a stop like SIGINT. Main thread only,
    like :class:`StopSignals` (elsewhere a handler cannot be installed)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, signal.default_int_handler)
