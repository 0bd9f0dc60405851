"""Runs grouped by (env, label) and reduced to a :class:`Group`: a mean curve or a level.

Choices this module makes, which a textbook plot leaves open (all apply identically to
every run):

- **Curve source.** By default curves are the *training* episodic return from
  ``metrics.jsonl`` against env steps, as in the paper's Fig. 2; ``source="eval"`` uses
  ``eval.jsonl`` instead (then every train run must have one).
- **Smoothing.** Per seed, a trailing moving average over the last ``smooth`` logged points
  (points, not env steps; the first points average what exists so far). ``smooth=1`` turns
  it off. Smoothing comes before interpolation, so it never sees interpolated values.
- **Step grid.** Seeds of one (env, label) group are interpolated (linearly) onto the
  union of their logged steps, clipped to the range every seed covers: from the latest
  first step to the earliest last step (the shortest run). Nothing is extrapolated and
  every grid point averages all seeds; seeds that log at the same steps (the usual case)
  are not interpolated at all.
- **Spread.** Bands and the table's ``±`` are the population std over seeds (numpy's
  ``ddof=0``), so a single-seed curve has a zero band. Zero-shot, random and checkpoint
  evaluations are horizontal levels: mean over seeds of each seed's ``mean_return``, std
  over seeds; with a single seed, the std over that seed's episodes (``std_return``).
- **Final return.** Per seed, the mean of its last ``final_window`` raw (unsmoothed) logged
  returns, each seed at its own end; then mean ± std over seeds. Success rate likewise.
- **One model per group.** When one label covers runs with different ``model`` values,
  the model name is appended (``label [model]``) so they are not averaged together.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlmagent.compare.labels import label_order
from vlmagent.compare.loading import RunRecord, logged_number
from vlmagent.errors import VlmAgentError
from vlmagent.rundir import EVALS as EVAL_FILE

SOURCES = ("metrics", "eval")


@dataclass(frozen=True)
class Group:
    """All seeds of one (env, label): either a curve (train runs) or a level (results)."""

    env: str
    label: str
    runs: tuple[RunRecord, ...]
    final_mean: float
    final_std: float
    success_rate: float | None
    steps: np.ndarray | None = None  # (G,) common step grid; None for a level
    mean: np.ndarray | None = None  # (G,) mean over seeds of the smoothed curves
    std: np.ndarray | None = None  # (G,) std over seeds
    #: A generating policy's share of invalid steps (final window / results), else None.
    invalid_share: float | None = None

    @property
    def is_curve(self) -> bool:
        return self.steps is not None


def smooth_curve(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average: point i is the mean of points max(0, i-window+1) .. i."""
    if window < 1:
        raise VlmAgentError(f"smoothing window must be >= 1, got {window}")
    values = np.asarray(values, dtype=np.float64)
    csum = np.concatenate([[0.0], np.cumsum(values)])  # (n+1,)
    idx = np.arange(len(values))
    lo = np.maximum(0, idx - window + 1)
    return (csum[idx + 1] - csum[lo]) / (idx + 1 - lo)


def common_grid(step_lists: Sequence[np.ndarray]) -> np.ndarray:
    """Union of the seeds' logged steps within [latest first step, earliest last step]."""
    start = max(float(s[0]) for s in step_lists)
    end = min(float(s[-1]) for s in step_lists)
    union = np.unique(np.concatenate(step_lists))
    return union[(union >= start) & (union <= end)]


def _nanmean(values: np.ndarray) -> float:
    values = values[~np.isnan(values)]
    return float(values.mean()) if values.size else math.nan


def _curve_group(env: str, label: str, runs: list[RunRecord], source: str, smooth: int,
                 final_window: int) -> Group:
    curves = []
    for run in runs:
        curve = run.metrics if source == "metrics" else run.evals
        if curve is None:
            raise VlmAgentError(f"train run {run.path} has no {EVAL_FILE} (needed for source=eval)")
        curves.append(curve)
    grid = common_grid([c.steps for c in curves])
    if grid.size == 0:
        raise VlmAgentError(f"the {label} runs on {env} cover no common range of env steps")
    per_seed = np.stack([  # (S, G)
        np.interp(grid, c.steps, smooth_curve(c.returns, smooth)) for c in curves
    ])
    finals = np.array([c.returns[-final_window:].mean() for c in curves])  # (S,)
    successes = np.array([_nanmean(c.success[-final_window:]) for c in curves])  # (S,)
    success = _nanmean(successes)
    invalid = _nanmean(np.array([_nanmean(c.invalid[-final_window:]) if c.invalid is not None
                                 else math.nan for c in curves]))
    return Group(
        env=env,
        label=label,
        runs=tuple(runs),
        final_mean=float(finals.mean()),
        final_std=float(finals.std()),
        success_rate=None if math.isnan(success) else success,
        steps=grid,
        mean=per_seed.mean(axis=0),
        std=per_seed.std(axis=0),
        invalid_share=None if math.isnan(invalid) else invalid,
    )


def _level_group(env: str, label: str, runs: list[RunRecord]) -> Group:
    results = [r.result for r in runs if r.result is not None]
    means = np.array([logged_number(r.get("mean_return")) for r in results])  # (S,)
    if len(results) > 1:
        std = float(means.std())
    else:
        std = logged_number(results[0].get("std_return"))
        returns = results[0].get("returns")
        if math.isnan(std) and isinstance(returns, list) and returns:
            std = float(np.std(np.asarray([logged_number(x) for x in returns])))
        if math.isnan(std):
            std = 0.0
    success = _nanmean(np.array([logged_number(r.get("success_rate")) for r in results]))
    invalid = _nanmean(np.array([logged_number(r.get("invalid_share")) for r in results]))
    return Group(
        env=env,
        label=label,
        runs=tuple(runs),
        final_mean=float(means.mean()),
        final_std=std,
        success_rate=None if math.isnan(success) else success,
        invalid_share=None if math.isnan(invalid) else invalid,
    )


def _model_name(model: str | None) -> str:
    if model is None:
        return "no model"
    return Path(model).name or model


def group_runs(runs: Sequence[RunRecord], *, smooth: int = 5, final_window: int = 5,
               source: str = "metrics") -> list[Group]:
    """Group runs by (env, label) and reduce each group to a curve or a level.

    ``smooth``: trailing moving-average window, in logged points (1 = no smoothing).
    ``final_window``: how many of each seed's last logged points make its final return.
    ``source``: ``"metrics"`` (training episodes, default) or ``"eval"`` (eval.jsonl).
    """
    if source not in SOURCES:
        raise VlmAgentError(f"unknown curve source {source!r}; choose one of {', '.join(SOURCES)}")
    if smooth < 1:
        raise VlmAgentError(f"smoothing window must be >= 1, got {smooth}")
    if final_window < 1:
        raise VlmAgentError(f"final window must be >= 1, got {final_window}")
    if not runs:
        raise VlmAgentError("no runs found")
    models: dict[str, set[str | None]] = {}
    for run in runs:
        models.setdefault(run.label, set()).add(run.model)
    keyed: dict[tuple[str, str], list[RunRecord]] = {}
    for run in runs:
        label = run.label
        if len(models[label]) > 1:  # never average two models into one curve
            label = f"{label} [{_model_name(run.model)}]"
        keyed.setdefault((run.env, label), []).append(run)
    groups = []
    for (env, label), members in sorted(keyed.items(),
                                        key=lambda kv: (kv[0][0], label_order(kv[0][1]))):
        if members[0].is_train:
            groups.append(_curve_group(env, label, members, source, smooth, final_window))
        else:
            groups.append(_level_group(env, label, members))
    return groups
