"""Finished run directories, read from disk into :class:`RunRecord` s.

Inputs are directories, found at any depth below the paths given:

- a *train run*: ``config.json`` (``env``, ``agent.kind``, ``seed``, ``model``) and
  ``metrics.jsonl`` (one line per PPO update), optionally ``eval.jsonl`` (periodic evals);
- a *result*: ``result.json`` written by ``zeroshot`` or ``eval``.

Choices made while reading (all apply identically to every run):

- **Missing points.** Updates in which no episode finished (``mean_return`` null or NaN)
  are skipped, not treated as zero; any other logged number that is null, NaN or not a
  number reads as NaN (= not logged).
- **Order.** A curve's points are sorted by env step (stably), since a resumed run may log
  out of order.
- **One load per directory.** A directory reached through two given paths is read once;
  the walk does not descend into a train run, whose checkpoints hold a model's own
  ``config.json``.

A :class:`RunRecord` is what a finished run left on disk; it is not
:class:`vlmagent.ppo.run.Run`, the live state of one process's training run.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlmagent.compare.labels import result_label, train_label
from vlmagent.errors import VlmAgentError
from vlmagent.rundir import CONFIG as CONFIG_FILE
from vlmagent.rundir import EVALS as EVAL_FILE
from vlmagent.rundir import METRICS as METRICS_FILE
from vlmagent.rundir import RESULT as RESULT_FILE


@dataclass(frozen=True)
class Curve:
    """Logged points of one run, in logging order, updates without a finished episode removed."""

    steps: np.ndarray  # (n,) env steps, increasing
    returns: np.ndarray  # (n,) mean episodic return at each step
    success: np.ndarray  # (n,) success rate at each step (NaN where not logged)
    invalid: np.ndarray | None = None  # (n,) a generating policy's invalid share (else NaN)


@dataclass(frozen=True)
class RunRecord:
    """One run directory: a train run (``metrics`` set) or a result (``result`` set)."""

    path: Path
    env: str
    label: str
    seed: int | None
    model: str | None
    metrics: Curve | None = None
    evals: Curve | None = None
    result: dict[str, Any] | None = None

    @property
    def is_train(self) -> bool:
        return self.metrics is not None


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise VlmAgentError(f"malformed JSON in {path}: {err}") from None
    except OSError as err:
        raise VlmAgentError(f"cannot read {path}: {err.strerror}") from None


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    records = []
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        raise VlmAgentError(f"cannot read {path}: {err.strerror}") from None
    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            raise VlmAgentError(f"malformed JSON in {path} line {lineno}: {err}") from None
        if not isinstance(record, dict):
            raise VlmAgentError(f"malformed JSON in {path} line {lineno}: expected an object")
        records.append(record)
    return records


def logged_number(value: Any) -> float:
    """A logged number as float; null, NaN and non-numbers become NaN (= not logged)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return math.nan
    return float(value)


def _curve(path: Path) -> Curve:
    records = _read_jsonl(path)
    if not records:
        raise VlmAgentError(f"{path} is empty")
    steps, returns, success, invalid = [], [], [], []
    for lineno, record in enumerate(records, start=1):
        step = logged_number(record.get("global_step"))
        if math.isnan(step):
            raise VlmAgentError(f"{path}: record {lineno} has no numeric global_step")
        ret = logged_number(record.get("mean_return"))
        if math.isnan(ret):
            continue  # no episode finished in this update: no point, not a zero
        steps.append(step)
        returns.append(ret)
        success.append(logged_number(record.get("success_rate")))
        invalid.append(logged_number(record.get("invalid_share")))
    if not steps:
        raise VlmAgentError(f"{path} logs no finished episode (every mean_return is null)")
    order = np.argsort(np.asarray(steps), kind="stable")  # resumed runs may log out of order
    return Curve(
        steps=np.asarray(steps, dtype=np.float64)[order],
        returns=np.asarray(returns, dtype=np.float64)[order],
        success=np.asarray(success, dtype=np.float64)[order],
        invalid=np.asarray(invalid, dtype=np.float64)[order],
    )


def _seed(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _is_train_config(path: Path) -> bool:
    """A ``config.json`` that belongs to a train run (a saved HF model also has one)."""
    try:
        config = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return isinstance(config, dict) and "env" in config and "agent" in config


def _train_model(config: dict[str, Any]) -> str | None:
    """The base model of a train run: the trainer stores it under ``agent.model`` (a
    top-level ``model`` is accepted too)."""
    agent = config.get("agent")
    for model in (agent.get("model") if isinstance(agent, dict) else None, config.get("model")):
        if isinstance(model, str):
            return model
    return None


def _load_train(run_dir: Path) -> RunRecord:
    config_path, metrics_path = run_dir / CONFIG_FILE, run_dir / METRICS_FILE
    if not config_path.is_file():
        raise VlmAgentError(f"train run {run_dir} has no {CONFIG_FILE}")
    if not metrics_path.is_file():
        raise VlmAgentError(f"train run {run_dir} has no {METRICS_FILE}")
    config = _read_json(config_path)
    if not isinstance(config, dict) or not isinstance(config.get("env"), str):
        raise VlmAgentError(f"{config_path} has no \"env\" name")
    eval_path = run_dir / EVAL_FILE
    evals = None
    if eval_path.is_file() and eval_path.stat().st_size > 0:
        evals = _curve(eval_path)
    return RunRecord(
        path=run_dir,
        env=config["env"],
        label=train_label(config.get("agent")),
        seed=_seed(config.get("seed")),
        model=_train_model(config),
        metrics=_curve(metrics_path),
        evals=evals,
    )


def _load_result(run_dir: Path) -> RunRecord:
    path = run_dir / RESULT_FILE
    result = _read_json(path)
    if not isinstance(result, dict) or not isinstance(result.get("env"), str):
        raise VlmAgentError(f"{path} has no \"env\" name")
    if math.isnan(logged_number(result.get("mean_return"))):
        raise VlmAgentError(f"{path} has no numeric mean_return")
    return RunRecord(
        path=run_dir,
        env=result["env"],
        label=result_label(result),
        seed=_seed(result.get("seed")),
        model=result.get("model") if isinstance(result.get("model"), str) else None,
        result=result,
    )


def _run_dirs(root: Path) -> list[tuple[Path, bool, bool]]:
    """(dir, is_train, has_result) for every run dir at or below ``root``, in sorted order.

    The walk does not descend into a train run: its checkpoints may hold a model's own
    ``config.json``.
    """
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        here = Path(dirpath)
        names = set(filenames)
        is_train = METRICS_FILE in names or (
            CONFIG_FILE in names and _is_train_config(here / CONFIG_FILE)
        )
        has_result = RESULT_FILE in names
        if is_train or has_result:
            found.append((here, is_train, has_result))
        if is_train:
            dirnames.clear()
    return found


def load_runs(paths: Sequence[Path | str]) -> list[RunRecord]:
    """Every train run and result found at or below ``paths`` (each dir loaded once).

    A path may be a run dir, a run's ``config.json``/``metrics.jsonl``/``result.json``, or
    any directory above run dirs. Raises VlmAgentError when a path does not exist or holds
    no run, a train run lacks (or has an empty) ``metrics.jsonl``, or a file is malformed.
    """
    if not paths:
        raise VlmAgentError("no run directories given")
    runs: list[RunRecord] = []
    seen: set[Path] = set()
    for given in paths:
        path = Path(given)
        if not path.exists():
            raise VlmAgentError(f"no such file or directory: {path}")
        if path.is_file():
            if path.name not in (CONFIG_FILE, METRICS_FILE, RESULT_FILE):
                raise VlmAgentError(f"{path} is not a run directory or run file")
            path = path.parent
            is_train = (path / METRICS_FILE).is_file() or (path / CONFIG_FILE).is_file()
            found = [(path, is_train, (path / RESULT_FILE).is_file())]
        else:
            found = _run_dirs(path)
            # A dir given explicitly with a config.json is a train run even if the config
            # lacks "env", so the user hears what is wrong with it instead of "no runs".
            if not found and (path / CONFIG_FILE).is_file():
                found = [(path, True, False)]
        if not found:
            raise VlmAgentError(f"no runs found under {path}")
        for run_dir, is_train, has_result in found:
            key = run_dir.resolve()
            if key in seen:
                continue
            seen.add(key)
            if is_train:
                runs.append(_load_train(run_dir))
            if has_result:
                runs.append(_load_result(run_dir))
    return runs
