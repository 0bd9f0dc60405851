"""The summary and the findings as rows, text cells, Markdown and rich tables.

Rows (:func:`summary_table`, and :func:`~vlmagent.compare.claims.findings`'s) are
JSON-able: a missing number is None, never NaN. Text cells (:func:`summary_cells`,
:func:`findings_cells`) are shared by the terminal's rich tables, the Markdown findings
and the HTML report, so every view writes a number the same way. rich is imported inside
the functions that draw, so importing this module stays cheap for the CLI.

**Steps to 50% / 90%.** Threshold = fraction × the best final mean return of any label
in that env. A curve's value is the first grid step at which the smoothed mean curve is
at or above it; a level's is 0 if the level is at or above it (no training needed);
None if never reached, or if the best final return is not positive.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from vlmagent.compare.curves import Group

if TYPE_CHECKING:
    from rich.table import Table


# ---------------------------------------------------------------- findings


def _fmt(value: float | None, spec: str) -> str:
    """``value`` formatted, or ``n/a`` for a missing one (None or NaN: JSON-safe rows)."""
    return "n/a" if value is None or math.isnan(value) else format(value, spec)


def _fmt_t(t: float | None) -> str:
    if t is None or math.isnan(t):
        return "n/a"
    return ("+inf" if t > 0 else "-inf") if math.isinf(t) else f"{t:.1f}"


#: Columns of :func:`findings_markdown` (and of the HTML report's findings table).
FINDINGS_COLUMNS = ("env", "finding", "a", "b", "mean a", "mean b", "a - b", "stderr", "t",
                    "95% CI", "n", "each seed: a - b (t)")


def findings_cells(row: dict[str, Any]) -> list[str]:
    """One finding as text cells under :data:`FINDINGS_COLUMNS` (a row of
    :func:`~vlmagent.compare.claims.findings` or its JSON-safe copy, where a missing number
    is None)."""
    lo, hi = row["ci95"]
    seeds = ", ".join(f"{s['seed']}: {_fmt(s['mean_diff'], '+.3f')} ({_fmt_t(s['t'])})"
                      for s in row.get("each_seed") or [])
    return [
        row["env"], row["claim"], row["a"], row["b"], _fmt(row["mean_a"], ".3f"),
        _fmt(row["mean_b"], ".3f"), _fmt(row["mean_diff"], "+.3f"), _fmt(row["stderr"], ".3f"),
        _fmt_t(row["t"]), f"[{_fmt(lo, '+.3f')}, {_fmt(hi, '+.3f')}]", str(row["n"]),
        seeds or "-",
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


# ---------------------------------------------------------------- summary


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
