"""The paper's Figure 2: one panel per env, return against env steps.

Curves are drawn with ±1 std bands, levels (zero-shot, random, evaluated checkpoints) as
dashed lines with bands; a label has one colour in every panel
(:func:`~vlmagent.compare.labels.label_colours`). matplotlib is imported inside
:func:`make_figure`, and without pyplot: no global figure state, no GUI backend, and no
cost for a caller that never draws.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from vlmagent.compare.curves import Group
from vlmagent.compare.labels import label_colours
from vlmagent.errors import VlmAgentError

if TYPE_CHECKING:
    from matplotlib.figure import Figure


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
