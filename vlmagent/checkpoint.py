"""Checkpoint directories: the agent's weights, ``vlmagent.json`` and ``trainer_state.pt``.

Layout of one checkpoint (a run's ``final/`` or ``checkpoints/step-N/``: :mod:`vlmagent.rundir`)::

    <weights>            whatever ``agent.save_weights`` writes: a LoRA adapter
                         (adapter_config.json, adapter_model.safetensors) and
                         value_head.safetensors for VLMs (with ``--critic adapter``
                         the critic's adapter and the value head in critic/),
                         model.safetensors for the CNN
    vlmagent.json        format_version, package_version, env, env_options, global_step,
                         weight_files, and "agent": ``agent.describe()`` (base model,
                         prompts, scoring, action names, ...)
    trainer_state.pt     optional, for resuming: optimizer/scheduler state, RNG states,
                         env replay state, counters; read with ``weights_only=True``

Writes are atomic: everything goes into a temporary sibling directory which is renamed
onto the target at the end, so a crash leaves either the old checkpoint or the new one,
never half of one. Every problem a user can cause while loading is a one-line
:class:`~vlmagent.errors.VlmAgentError`.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlmagent import __version__
from vlmagent.errors import VlmAgentError, first_line

FORMAT_VERSION = 1
INFO_FILE = "vlmagent.json"
STATE_FILE = "trainer_state.pt"


@dataclass(frozen=True)
class Checkpoint:
    """A validated checkpoint directory."""

    path: Path
    info: dict[str, Any]
    """The parsed ``vlmagent.json``."""

    @property
    def global_step(self) -> int:
        return int(self.info.get("global_step", 0))

    @property
    def agent_description(self) -> dict[str, Any]:
        return dict(self.info["agent"])

    @property
    def resumable(self) -> bool:
        return (self.path / STATE_FILE).is_file()

    def trainer_state(self) -> dict[str, Any]:
        """Load ``trainer_state.pt`` (tensors and plain Python data only)."""
        import torch

        path = self.path / STATE_FILE
        if not path.is_file():
            raise VlmAgentError(f"checkpoint {self.path} has no {STATE_FILE}; it cannot be resumed")
        try:
            return torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001  (any unpickling failure is a bad file)
            if "Weights only load failed" in str(exc):
                # Not torch's hint to retry unsafely: the file is simply not ours.
                raise VlmAgentError(
                    f"cannot read {path}: it is not a vlmagent trainer state (damaged, or "
                    "holding objects other than tensors and plain data); it was not loaded"
                ) from None
            raise VlmAgentError(f"cannot read {path}: {first_line(exc)}") from None


def _fsync_tree(root: Path) -> None:
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            with open(os.path.join(dirpath, name), "rb") as fh:
                os.fsync(fh.fileno())


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every filesystem lets a directory be opened
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


_TMP, _OLD = ".tmp-", ".old-"


def is_leftover(path: Path) -> bool:
    """A folder :func:`atomic_directory` left behind when its process was killed (the new
    one half-written, or the old one not yet deleted)."""
    name = Path(path).name
    return name.startswith(".") and (_TMP in name or _OLD in name)


def is_checkpoint(path: Path) -> bool:
    """A complete checkpoint folder (its ``vlmagent.json`` is written last)."""
    return (Path(path) / INFO_FILE).is_file()


@contextlib.contextmanager
def atomic_directory(target: Path) -> Iterator[Path]:
    """Yield a temporary directory that becomes ``target`` when the block succeeds.

    An existing ``target`` is replaced: it is renamed aside, the new one renamed in,
    and the old one deleted. On any exception the temporary directory is removed and
    ``target`` is untouched.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tag = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp = target.parent / f".{target.name}{_TMP}{tag}"
    tmp.mkdir()
    try:
        yield tmp
        _fsync_tree(tmp)
        if target.exists():
            old = target.parent / f".{target.name}{_OLD}{tag}"
            os.rename(target, old)
            os.rename(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, target)
        _fsync_dir(target.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def save_checkpoint(
    directory: Path,
    agent: Any,
    trainer_state: dict[str, Any] | None,
    meta: dict[str, Any],
) -> Path:
    """Write a checkpoint of ``agent`` to ``directory`` atomically; returns the path.

    ``meta`` holds what the agent does not know: ``env``, ``env_options``,
    ``global_step`` (and anything else worth keeping, stored as given).
    """
    import torch

    directory = Path(directory)
    with atomic_directory(directory) as tmp:
        agent.save_weights(tmp)
        weight_files = sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*") if p.is_file())
        if trainer_state is not None:
            torch.save(trainer_state, tmp / STATE_FILE)
        info = {
            "format_version": FORMAT_VERSION,
            "package_version": __version__,
            "env": meta.get("env"),
            "env_options": dict(meta.get("env_options") or {}),
            "global_step": int(meta.get("global_step", 0)),
            **{k: v for k, v in meta.items() if k not in ("env", "env_options", "global_step")},
            "weight_files": weight_files,
            "agent": agent.describe(),
        }
        # Written last: a directory with vlmagent.json is complete.
        (tmp / INFO_FILE).write_text(json.dumps(info, indent=2) + "\n")
    return directory


def load_checkpoint(directory: Path) -> Checkpoint:
    """Validate a checkpoint directory and parse its ``vlmagent.json``."""
    path = Path(directory)
    if not path.exists():
        raise VlmAgentError(f"checkpoint directory {path} does not exist")
    if not path.is_dir():
        raise VlmAgentError(f"checkpoint {path} is not a directory")
    info_path = path / INFO_FILE
    if not is_checkpoint(path):
        raise VlmAgentError(f"{path} is not a vlmagent checkpoint (no {INFO_FILE})")
    try:
        info = json.loads(info_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise VlmAgentError(f"{info_path} is not valid JSON: {first_line(exc)}") from None
    if not isinstance(info, dict):
        raise VlmAgentError(f"{info_path} is malformed: expected a JSON object")
    version = info.get("format_version")
    if version != FORMAT_VERSION:
        raise VlmAgentError(
            f"{info_path} has format version {version!r}; "
            f"this vlmagent reads version {FORMAT_VERSION}"
        )
    agent = info.get("agent")
    if not isinstance(agent, dict) or "kind" not in agent or "action_names" not in agent:
        raise VlmAgentError(f"{info_path} is malformed: no agent kind and action names")
    for name in info.get("weight_files") or []:
        if not (path / name).is_file():
            raise VlmAgentError(f"checkpoint {path} is missing {name}")
    return Checkpoint(path=path, info=info)


def rebuild_agent(directory: Path | Checkpoint) -> Any:
    """Rebuild the agent a checkpoint was saved from, with its trained weights
    (:func:`vlmagent.agents.build_agent` from the checkpoint's description and weights)."""
    from vlmagent.agents import build_agent

    ckpt = directory if isinstance(directory, Checkpoint) else load_checkpoint(directory)
    return build_agent(ckpt.agent_description, ckpt.info.get("env"),
                       ckpt.info.get("env_options"), weights=ckpt.path)
