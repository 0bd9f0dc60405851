"""Paired comparisons of two policies on the same evaluation episodes.

Every learning claim vlmagent makes (``train``'s closing line, ``compare``'s findings,
``bench/learning.py``) is a *paired* difference: policy A and policy B played the same
episodes (same env seeds, and, because :func:`vlmagent.evaluate.evaluate` seeds each
episode's sampler with its env seed, the same random numbers), so the per-episode
differences cancel most of the episode-to-episode variance. Reported: the mean paired
difference, its standard error (sample std, ``ddof=1``, over sqrt n), ``t`` = mean / stderr
and a normal-approximation 95% interval (n is 100+ where it matters).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from vlmagent.errors import VlmAgentError


@dataclass(frozen=True)
class PairedDiff:
    """Mean of ``a - b`` over paired episodes."""

    mean_diff: float
    stderr: float
    t: float
    """``mean_diff / stderr``; ``inf`` (signed) when every difference is the same non-zero
    number, ``nan`` when there is none or all are zero."""
    ci95: tuple[float, float]
    n: int
    mean_a: float
    mean_b: float

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["ci95"] = list(self.ci95)
        return d


def paired_diff(a: Sequence[float], b: Sequence[float]) -> PairedDiff:
    """The paired difference ``a - b`` (same length, same episodes in the same order)."""
    x = np.asarray(a, dtype=np.float64)
    y = np.asarray(b, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise VlmAgentError(f"paired returns need equal lengths, got {x.size} and {y.size}")
    n = int(x.size)
    if n == 0:
        nan = float("nan")
        return PairedDiff(nan, nan, nan, (nan, nan), 0, nan, nan)
    d = x - y
    mean = float(d.mean())
    stderr = float(d.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    if n > 1 and stderr == 0:
        t = float("nan") if mean == 0 else math.copysign(math.inf, mean)
    else:
        t = mean / stderr if n > 1 else float("nan")
    half = 1.96 * stderr if n > 1 else float("nan")
    return PairedDiff(mean, stderr, t, (mean - half, mean + half), n, float(x.mean()),
                      float(y.mean()))


def pair_by_seed(a: Mapping[int, float], b: Mapping[int, float]) -> tuple[list[float], list[float]]:
    """Returns of the episodes (env seeds) both evaluations played, in seed order."""
    common = sorted(set(a) & set(b))
    return [a[s] for s in common], [b[s] for s in common]


def format_diff(d: PairedDiff, digits: int = 3) -> str:
    """``+0.120 (t 3.4, 95% CI [+0.05, +0.19], n 300)``."""
    if d.n == 0:
        return "no paired episodes"
    t = "inf" if math.isinf(d.t) else ("nan" if math.isnan(d.t) else f"{d.t:.1f}")
    lo, hi = d.ci95
    ci = "" if math.isnan(lo) else f", 95% CI [{lo:+.2f}, {hi:+.2f}]"
    return f"{d.mean_diff:+.{digits}f} (t {t}{ci}, n {d.n})"
