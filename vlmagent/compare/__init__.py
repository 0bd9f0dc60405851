"""Learning curves, summary tables and the paper's Figure 2 from finished run directories.

One module per job, composed by :func:`compare` (what ``vlmagent compare`` calls):

- :mod:`~vlmagent.compare.loading`: run directories (train runs and ``result.json``
  files) read into :class:`RunRecord` s;
- :mod:`~vlmagent.compare.labels`: what each run is called, the legend order and colours;
- :mod:`~vlmagent.compare.curves`: runs grouped by (env, label) into a :class:`Group`,
  a smoothed mean curve on a common step grid or a level;
- :mod:`~vlmagent.compare.claims`: the paper's findings (Q1-Q3) as paired differences;
- :mod:`~vlmagent.compare.tables`: the summary and the findings as rows, text cells,
  Markdown and rich tables;
- :mod:`~vlmagent.compare.figure`: the matplotlib figure.

Each module's docstring lists the choices it makes that a textbook plot leaves open.
Importing the package stays cheap (numpy only): rich and matplotlib are imported by the
functions that draw.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vlmagent.compare.claims import CLAIMS, findings
from vlmagent.compare.curves import SOURCES, Group, common_grid, group_runs, smooth_curve
from vlmagent.compare.figure import make_figure, plot
from vlmagent.compare.labels import label_colours
from vlmagent.compare.loading import Curve, RunRecord, load_runs
from vlmagent.compare.tables import (
    FINDINGS_COLUMNS,
    SUMMARY_COLUMNS,
    findings_cells,
    findings_markdown,
    render_findings,
    render_tables,
    summary_cells,
    summary_table,
)

__all__ = [
    "CLAIMS",
    "FINDINGS_COLUMNS",
    "SOURCES",
    "SUMMARY_COLUMNS",
    "Curve",
    "Group",
    "RunRecord",
    "common_grid",
    "compare",
    "findings",
    "findings_cells",
    "findings_markdown",
    "group_runs",
    "label_colours",
    "load_runs",
    "make_figure",
    "plot",
    "render_findings",
    "render_tables",
    "smooth_curve",
    "summary_cells",
    "summary_table",
]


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
