"""The paper's findings (Q1-Q3) as paired differences on like-for-like episodes.

A finding compares two levels of one env on the episodes both played (the same env
seeds, so the same evaluation episodes), not their means over different episodes: the
pairing removes the episode-to-episode variance both agents share. The statistics
themselves (mean difference, standard error, t, 95% interval) are :mod:`vlmagent.stats`'s;
their text and tables are :mod:`vlmagent.compare.tables`'.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from vlmagent.compare.curves import Group
from vlmagent.compare.loading import logged_number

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
            played.setdefault(int(s), []).append(logged_number(r))
    return {s: float(np.mean(v)) for s, v in played.items()}


def _returns_by_run_seed(group: Group) -> dict[int, dict[int, float]]:
    """Run seed -> (env seed -> return) of a level group's results that have a seed."""
    out: dict[int, dict[int, float]] = {}
    for run in group.runs:
        result = run.result or {}
        seeds, returns = result.get("seeds"), result.get("returns")
        if run.seed is None or not isinstance(seeds, list) or not isinstance(returns, list):
            continue
        mine = out.setdefault(int(run.seed), {})
        for s, r in zip(seeds, returns, strict=False):
            mine[int(s)] = logged_number(r)
    return out


def _each_seed(a: Group, b: Group) -> list[dict[str, Any]]:
    """The paired difference of each run seed both groups have, on that seed's common
    episodes: ``[{"seed", "mean_diff", "t", "n"}]`` in seed order."""
    from vlmagent.stats import pair_by_seed, paired_diff

    ra, rb = _returns_by_run_seed(a), _returns_by_run_seed(b)
    rows = []
    for seed in sorted(set(ra) & set(rb)):
        xa, xb = pair_by_seed(ra[seed], rb[seed])
        if xa:
            d = paired_diff(xa, xb)
            rows.append({"seed": seed, "mean_diff": d.mean_diff, "t": d.t, "n": d.n})
    return rows


def findings(groups: Sequence[Group]) -> list[dict[str, Any]]:
    """The paper's findings per env, each a paired difference on like-for-like episodes.

    For each env and claim whose two labels both have results with per-episode returns, the
    episodes both played (same env seeds, so the same evaluation episodes) are paired:
    ``mean_diff`` = mean of (a - b), ``stderr``, ``t``, ``ci95`` and ``n`` as in
    :mod:`vlmagent.stats`; ``each_seed``: the same for each run seed alone (a's and b's
    results of that seed, on their common episodes). Labels split by model (``label
    [model]``) are compared pairwise. Claims without both sides, or with no common
    episode, are left out.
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
                        "each_seed": _each_seed(a, b),
                    })
    return rows
