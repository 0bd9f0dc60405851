"""Learning curves, summary tables and the paper's Figure 2 from finished run directories.

Inputs are directories, found at any depth below the paths given:

- a *train run*: ``config.json`` (``env``, ``agent.kind``, ``seed``, ``model``) and
  ``metrics.jsonl`` (one line per PPO update), optionally ``eval.jsonl`` (periodic evals);
- a *result*: ``result.json`` written by ``zeroshot`` or ``eval``.

Choices this module makes, which a textbook plot leaves open (all apply identically to
every run):

- **Curve source.** By default curves are the *training* episodic return from
  ``metrics.jsonl`` against env steps, as in the paper's Fig. 2; ``source="eval"`` uses
  ``eval.jsonl`` instead (then every train run must have one). Updates in which no episode
  finished (``mean_return`` null or NaN) are skipped, not treated as zero.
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
- **Steps to 50% / 90%.** Threshold = fraction × the best final mean return of any label
  in that env. A curve's value is the first grid step at which the smoothed mean curve is
  at or above it; a level's is 0 if the level is at or above it (no training needed);
  None if never reached, or if the best final return is not positive.
- **Labels.** Train runs: ``VLM-PPO`` / ``CNN-PPO``; results: ``VLM zero-shot``,
  ``Random``, and ``VLM-PPO (eval)`` / ``CNN-PPO (eval)`` for evaluated checkpoints. When
  one label covers runs with different ``model`` values, the model name is appended so
  they are not averaged together.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vlmagent.errors import VlmAgentError
from vlmagent.rundir import CONFIG as CONFIG_FILE
from vlmagent.rundir import EVALS as EVAL_FILE
from vlmagent.rundir import METRICS as METRICS_FILE
from vlmagent.rundir import RESULT as RESULT_FILE

if TYPE_CHECKING:
    from matplotlib.figure import Figure
    from rich.table import Table

SOURCES = ("metrics", "eval")

# Legend order and colours of the paper's four agents; any other label comes after them
# (alphabetically) and takes the next unused colour, so a label looks the same in every panel.
_KNOWN_LABELS = {
    "VLM-PPO": "tab:blue",
    "VLM zero-shot": "tab:orange",
    "CNN-PPO": "tab:green",
    "Random": "tab:gray",
    "VLM-PPO (eval)": "tab:purple",
    "CNN-PPO (eval)": "tab:olive",
}
_SPARE_COLOURS = ("tab:red", "tab:brown", "tab:pink", "tab:cyan", "black", "gold")


@dataclass(frozen=True)
class Curve:
    """Logged points of one run, in logging order, updates without a finished episode removed."""

    steps: np.ndarray  # (n,) env steps, increasing
    returns: np.ndarray  # (n,) mean episodic return at each step
    success: np.ndarray  # (n,) success rate at each step (NaN where not logged)
    invalid: np.ndarray | None = None  # (n,) a generating policy's invalid share (else NaN)


@dataclass(frozen=True)
class Run:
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


@dataclass(frozen=True)
class Group:
    """All seeds of one (env, label): either a curve (train runs) or a level (results)."""

    env: str
    label: str
    runs: tuple[Run, ...]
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


# ---------------------------------------------------------------- loading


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


def _number(value: Any) -> float:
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
        step = _number(record.get("global_step"))
        if math.isnan(step):
            raise VlmAgentError(f"{path}: record {lineno} has no numeric global_step")
        ret = _number(record.get("mean_return"))
        if math.isnan(ret):
            continue  # no episode finished in this update: no point, not a zero
        steps.append(step)
        returns.append(ret)
        success.append(_number(record.get("success_rate")))
        invalid.append(_number(record.get("invalid_share")))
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


def _agent_name(kind: str, policy: Any) -> str:
    """``VLM``, or ``VLM-gen`` for the generating policy (``--policy generate``)."""
    return kind.upper() + ("-gen" if policy == "generate" else "")


def _train_label(agent: Any, policy: Any = None) -> str:
    kind = agent.get("kind") if isinstance(agent, dict) else agent
    if not isinstance(kind, str) or not kind:
        return "unknown-PPO"
    if isinstance(agent, dict) and policy is None:
        policy = (agent.get("config") or {}).get("policy")
    return f"{_agent_name(kind, policy)}-PPO"


def _result_label(result: dict[str, Any]) -> str:
    agent = str(result.get("agent") or "unknown")
    if agent == "random":
        return "Random"
    kind = result.get("kind") or ("eval" if result.get("checkpoint") else "zeroshot")
    if kind == "eval":
        return f"{_train_label(agent, result.get('policy'))} (eval)"
    return f"{_agent_name(agent, result.get('policy'))} zero-shot"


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


def _load_train(run_dir: Path) -> Run:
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
    return Run(
        path=run_dir,
        env=config["env"],
        label=_train_label(config.get("agent")),
        seed=_seed(config.get("seed")),
        model=_train_model(config),
        metrics=_curve(metrics_path),
        evals=evals,
    )


def _load_result(run_dir: Path) -> Run:
    path = run_dir / RESULT_FILE
    result = _read_json(path)
    if not isinstance(result, dict) or not isinstance(result.get("env"), str):
        raise VlmAgentError(f"{path} has no \"env\" name")
    if math.isnan(_number(result.get("mean_return"))):
        raise VlmAgentError(f"{path} has no numeric mean_return")
    return Run(
        path=run_dir,
        env=result["env"],
        label=_result_label(result),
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


def load_runs(paths: Sequence[Path | str]) -> list[Run]:
    """Every train run and result found at or below ``paths`` (each dir loaded once).

    A path may be a run dir, a run's ``config.json``/``metrics.jsonl``/``result.json``, or
    any directory above run dirs. Raises VlmAgentError when a path does not exist or holds
    no run, a train run lacks (or has an empty) ``metrics.jsonl``, or a file is malformed.
    """
    if not paths:
        raise VlmAgentError("no run directories given")
    runs: list[Run] = []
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


# ---------------------------------------------------------------- grouping and curves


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


def _curve_group(env: str, label: str, runs: list[Run], source: str, smooth: int,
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


def _level_group(env: str, label: str, runs: list[Run]) -> Group:
    results = [r.result for r in runs if r.result is not None]
    means = np.array([_number(r.get("mean_return")) for r in results])  # (S,)
    if len(results) > 1:
        std = float(means.std())
    else:
        std = _number(results[0].get("std_return"))
        returns = results[0].get("returns")
        if math.isnan(std) and isinstance(returns, list) and returns:
            std = float(np.std(np.asarray([_number(x) for x in returns])))
        if math.isnan(std):
            std = 0.0
    success = _nanmean(np.array([_number(r.get("success_rate")) for r in results]))
    invalid = _nanmean(np.array([_number(r.get("invalid_share")) for r in results]))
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


def group_runs(runs: Sequence[Run], *, smooth: int = 5, final_window: int = 5,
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
    keyed: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        label = run.label
        if len(models[label]) > 1:  # never average two models into one curve
            label = f"{label} [{_model_name(run.model)}]"
        keyed.setdefault((run.env, label), []).append(run)
    groups = []
    for (env, label), members in sorted(keyed.items(), key=lambda kv: (kv[0][0], _order(kv[0][1]))):
        if members[0].is_train:
            groups.append(_curve_group(env, label, members, source, smooth, final_window))
        else:
            groups.append(_level_group(env, label, members))
    return groups


def _order(label: str) -> tuple[int, str]:
    base = label.split(" [", 1)[0]
    known = list(_KNOWN_LABELS)
    return (known.index(base) if base in known else len(known), label)


def label_colours(labels: Sequence[str]) -> dict[str, str]:
    """A fixed colour per label: the paper's agents keep theirs, others take spares in order."""
    colours: dict[str, str] = {}
    used = set()
    for label in sorted(set(labels), key=_order):
        if label in _KNOWN_LABELS and _KNOWN_LABELS[label] not in used:
            colours[label] = _KNOWN_LABELS[label]
        else:
            spare = [c for c in _SPARE_COLOURS + tuple(_KNOWN_LABELS.values()) if c not in used]
            colours[label] = spare[0] if spare else "black"
        used.add(colours[label])
    return colours


# ---------------------------------------------------------------- findings

#: The paper's three findings: (claim, label of a, label of b), each "a beats b".
CLAIMS = (
    ("Q1: VLM-PPO above CNN-PPO", "VLM-PPO (eval)", "CNN-PPO (eval)"),
    ("Q2: zero-shot above random", "VLM zero-shot", "Random"),
    ("Q3: VLM-PPO above zero-shot", "VLM-PPO (eval)", "VLM zero-shot"),
)


def _episode_returns(group: Group) -> dict[int, float]:
    """Env seed -> return over every result of a level group (a seed played twice: mean)."""
    played: dict[int, list[float]] = {}
    for run in group.runs:
        result = run.result or {}
        seeds, returns = result.get("seeds"), result.get("returns")
        if not isinstance(seeds, list) or not isinstance(returns, list):
            continue
        for s, r in zip(seeds, returns, strict=False):
            played.setdefault(int(s), []).append(_number(r))
    return {s: float(np.mean(v)) for s, v in played.items()}


def findings(groups: Sequence[Group]) -> list[dict[str, Any]]:
    """The paper's findings per env, each a paired difference on like-for-like episodes.

    For each env and claim whose two labels both have results with per-episode returns, the
    episodes both played (same env seeds, so the same evaluation episodes) are paired:
    ``mean_diff`` = mean of (a - b), ``stderr``, ``t``, ``ci95`` and ``n`` as in
    :mod:`vlmagent.stats`. Labels split by model (``label [model]``) are compared pairwise.
    Claims without both sides, or with no common episode, are left out.
    """
    from vlmagent.stats import pair_by_seed, paired_diff

    levels = [g for g in groups if not g.is_curve]
    rows = []
    envs = sorted({g.env for g in levels})
    for env in envs:
        here = [g for g in levels if g.env == env]
        for claim, a_base, b_base in CLAIMS:
            for a in (g for g in here if g.label.split(" [", 1)[0] == a_base):
                for b in (g for g in here if g.label.split(" [", 1)[0] == b_base):
                    xa, xb = pair_by_seed(_episode_returns(a), _episode_returns(b))
                    if not xa:
                        continue
                    d = paired_diff(xa, xb)
                    rows.append({
                        "env": env, "claim": claim, "a": a.label, "b": b.label,
                        "mean_a": d.mean_a, "mean_b": d.mean_b, "mean_diff": d.mean_diff,
                        "stderr": d.stderr, "t": d.t, "ci95": list(d.ci95), "n": d.n,
                    })
    return rows


def _fmt(value: float | None, spec: str) -> str:
    """``value`` formatted, or ``n/a`` for a missing one (None or NaN: JSON-safe rows)."""
    return "n/a" if value is None or math.isnan(value) else format(value, spec)


def _fmt_t(t: float | None) -> str:
    if t is None or math.isnan(t):
        return "n/a"
    return ("+inf" if t > 0 else "-inf") if math.isinf(t) else f"{t:.1f}"


#: Columns of :func:`findings_markdown` (and of the HTML report's findings table).
FINDINGS_COLUMNS = ("env", "finding", "a", "b", "mean a", "mean b", "a - b", "stderr", "t",
                    "95% CI", "n")


def findings_cells(row: dict[str, Any]) -> list[str]:
    """One finding as text cells under :data:`FINDINGS_COLUMNS` (a row of :func:`findings`
    or its JSON-safe copy, where a missing number is None)."""
    lo, hi = row["ci95"]
    return [
        row["env"], row["claim"], row["a"], row["b"], _fmt(row["mean_a"], ".3f"),
        _fmt(row["mean_b"], ".3f"), _fmt(row["mean_diff"], "+.3f"), _fmt(row["stderr"], ".3f"),
        _fmt_t(row["t"]), f"[{_fmt(lo, '+.3f')}, {_fmt(hi, '+.3f')}]", str(row["n"]),
    ]


def findings_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The findings as a Markdown table (what the README's findings table is)."""
    lines = [
        "| " + " | ".join(FINDINGS_COLUMNS) + " |",
        "|" + "---|" * len(FINDINGS_COLUMNS),
    ]
    for r in rows:
        lines.append("| " + " | ".join(findings_cells(r)) + " |")
    return "\n".join(lines) + "\n"


def render_findings(rows: Sequence[dict[str, Any]]) -> Table:
    """The findings as one rich table."""
    from rich.table import Table

    table = Table(title="findings (paired on the same evaluation episodes)", title_justify="left")
    for col in ("env", "finding", "a - b", "t", "95% CI", "n"):
        table.add_column(col, justify="right" if col in ("a - b", "t", "n") else "left")
    for r in rows:
        lo, hi = r["ci95"]
        table.add_row(r["env"], f"{r['claim']} ({r['mean_a']:.3f} vs {r['mean_b']:.3f})",
                      f"{r['mean_diff']:+.3f}", _fmt_t(r["t"]), f"[{lo:+.3f}, {hi:+.3f}]",
                      str(r["n"]))
    return table


# ---------------------------------------------------------------- table


def _first_step_at(group: Group, threshold: float) -> int | None:
    if group.is_curve:
        assert group.steps is not None and group.mean is not None
        hits = np.nonzero(group.mean >= threshold)[0]
        return int(group.steps[hits[0]]) if hits.size else None
    return 0 if group.final_mean >= threshold else None


def summary_table(groups: Sequence[Group]) -> list[dict[str, Any]]:
    """One row per (env, label), in plotting order; every value is JSON-able (None, not NaN).

    Keys: env, label, final_mean, final_std, success_rate, invalid_share (a generating
    policy's share of invalid steps, else None), steps_to_50, steps_to_90, seeds (number of
    runs), last_step (end of the common step grid; None for a level).
    """
    best: dict[str, float] = {}
    for group in groups:
        best[group.env] = max(best.get(group.env, -math.inf), group.final_mean)
    rows = []
    for group in groups:
        top = best[group.env]
        reach = {}
        for frac in (50, 90):
            reach[frac] = _first_step_at(group, top * frac / 100) if top > 0 else None
        rows.append({
            "env": group.env,
            "label": group.label,
            "final_mean": group.final_mean,
            "final_std": group.final_std,
            "success_rate": group.success_rate,
            "invalid_share": group.invalid_share,
            "steps_to_50": reach[50],
            "steps_to_90": reach[90],
            "seeds": len(group.runs),
            "last_step": int(group.steps[-1]) if group.steps is not None else None,
        })
    return rows


#: Columns of one env's summary table (:func:`render_tables`, the HTML report).
SUMMARY_COLUMNS = ("Agent", "Final return", "Success", "Steps to 50%", "Steps to 90%", "Seeds",
                   "Invalid steps")


def summary_cells(row: dict[str, Any]) -> list[str]:
    """One :func:`summary_table` row as text cells under :data:`SUMMARY_COLUMNS`."""

    def steps(value: int | None) -> str:
        return "never" if value is None else f"{value:,}"

    success = row["success_rate"]
    return [
        row["label"],
        f"{row['final_mean']:.3f} ± {row['final_std']:.3f}",
        "-" if success is None else f"{success:.0%}",
        steps(row["steps_to_50"]),
        steps(row["steps_to_90"]),
        str(row["seeds"]),
        "-" if row.get("invalid_share") is None else f"{row['invalid_share']:.0%}",
    ]


def render_tables(rows: Sequence[dict[str, Any]]) -> list[Table]:
    """One ``rich.table.Table`` per env (title = env) from ``summary_table`` rows."""
    from rich.table import Table

    tables: dict[str, Table] = {}
    for row in rows:
        table = tables.get(row["env"])
        if table is None:
            table = Table(title=row["env"])
            table.add_column(SUMMARY_COLUMNS[0])
            for name in SUMMARY_COLUMNS[1:]:
                table.add_column(name, justify="right")
            tables[row["env"]] = table
        table.add_row(*summary_cells(row))
    return list(tables.values())


# ---------------------------------------------------------------- plot


def make_figure(groups: Sequence[Group]) -> Figure:
    """One panel per env (sorted, title = env): curves with ±1 std bands, levels as bands."""
    from matplotlib.figure import Figure  # no pyplot: no global state, no GUI backend

    envs = sorted({g.env for g in groups})
    if not envs:
        raise VlmAgentError("no runs to plot")
    colours = label_colours([g.label for g in groups])
    ncols = min(3, len(envs))
    nrows = math.ceil(len(envs) / ncols)
    fig = Figure(figsize=(5 * ncols, 3.8 * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax in axes[len(envs):]:
        fig.delaxes(ax)
    for ax, env in zip(axes, envs, strict=False):  # extra axes were deleted
        members = [g for g in groups if g.env == env]
        max_step = max((float(g.steps[-1]) for g in members if g.steps is not None), default=0.0)
        for group in members:
            colour = colours[group.label]
            if group.is_curve:
                assert group.mean is not None and group.std is not None
                ax.plot(group.steps, group.mean, color=colour, label=group.label)
                ax.fill_between(group.steps, group.mean - group.std, group.mean + group.std,
                                color=colour, alpha=0.2, linewidth=0)
            else:
                ax.axhline(group.final_mean, color=colour, linestyle="--", label=group.label)
                ax.axhspan(group.final_mean - group.final_std, group.final_mean + group.final_std,
                           color=colour, alpha=0.15, linewidth=0)
        ax.set_xlim(0, max_step if max_step > 0 else 1)
        ax.set_title(env)
        ax.set_xlabel("env steps")
        ax.set_ylabel("episodic return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    return fig


def plot(groups: Sequence[Group], out: Path | str) -> Path:
    """Draw ``make_figure(groups)`` to the PNG ``out`` (parent dirs created)."""
    out = Path(out)
    fig = make_figure(groups)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=120)
    return out


# ---------------------------------------------------------------- one call for the CLI


def _floats(values: np.ndarray) -> list[float]:
    return [float(v) for v in values]


def compare(paths: Sequence[Path | str], out_png: Path | str | None = None, *, smooth: int = 5,
            final_window: int = 5, source: str = "metrics") -> dict[str, Any]:
    """Load, group, tabulate and (if ``out_png``) plot; returns a JSON-able dict.

    ``{"settings": {...}, "png": str|None, "table": [rows], "findings": [rows],
    "envs": {env: {label: {"row", "runs", "curve": {"steps", "mean", "std"}|None,
    "level": {"mean", "std"}|None}}}}``.
    ``table`` rows feed ``render_tables``. An orchestrator passes the run dirs it made.
    """
    groups = group_runs(load_runs(paths), smooth=smooth, final_window=final_window,
                        source=source)
    rows = summary_table(groups)
    from vlmagent.fileio import json_safe, write_json_atomic, write_text_atomic

    paired = findings(groups)
    found = json_safe(paired)
    png = str(plot(groups, out_png)) if out_png is not None else None
    if out_png is not None:
        folder = Path(out_png).parent
        write_json_atomic(folder / "findings.json", found)
        write_text_atomic(folder / "findings.md", findings_markdown(paired))
    envs: dict[str, dict[str, Any]] = {}
    for group, row in zip(groups, rows, strict=True):
        entry: dict[str, Any] = {
            "row": row,
            "runs": [str(r.path) for r in group.runs],
            "curve": None,
            "level": None,
        }
        if group.is_curve:
            assert group.steps is not None and group.mean is not None and group.std is not None
            entry["curve"] = {"steps": [int(s) for s in group.steps],
                              "mean": _floats(group.mean), "std": _floats(group.std)}
        else:
            entry["level"] = {"mean": group.final_mean, "std": group.final_std}
        envs.setdefault(group.env, {})[group.label] = entry
    return {
        "settings": {"smooth": smooth, "final_window": final_window, "source": source},
        "png": png,
        "table": rows,
        "findings": found,
        "envs": envs,
    }

