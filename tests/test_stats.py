"""Paired differences against hand-computed values."""

import math

import pytest

from vlmagent.errors import VlmAgentError
from vlmagent.stats import format_diff, pair_by_seed, paired_diff


def test_paired_diff_against_hand_computed_values():
    # differences 0.5, 0, 1, 0.5: mean 0.5, sample std sqrt(1/6), stderr sqrt(1/6)/2
    d = paired_diff([1.0, 0.0, 1.0, 0.5], [0.5, 0.0, 0.0, 0.0])
    stderr = math.sqrt(1 / 6) / 2
    assert d.n == 4
    assert d.mean_diff == pytest.approx(0.5)
    assert d.stderr == pytest.approx(stderr)
    assert d.t == pytest.approx(0.5 / stderr)
    assert d.ci95 == pytest.approx((0.5 - 1.96 * stderr, 0.5 + 1.96 * stderr))
    assert (d.mean_a, d.mean_b) == pytest.approx((0.625, 0.125))


def test_degenerate_cases():
    same = paired_diff([1.0, 1.0], [0.0, 0.0])
    assert same.t == math.inf and same.stderr == 0
    assert math.isnan(paired_diff([0.3, 0.2], [0.3, 0.2]).t)
    assert paired_diff([], []).n == 0
    assert format_diff(paired_diff([], [])) == "no paired episodes"
    with pytest.raises(VlmAgentError):
        paired_diff([1.0], [1.0, 2.0])


def test_pair_by_seed_keeps_common_episodes_in_seed_order():
    a = {3: 1.0, 1: 0.5, 2: 0.0}
    b = {2: 0.25, 3: 0.0, 9: 1.0}
    assert pair_by_seed(a, b) == ([0.0, 1.0], [0.25, 0.0])


def test_format_diff():
    text = format_diff(paired_diff([1.0, 0.0, 1.0, 0.5], [0.5, 0.0, 0.0, 0.0]))
    assert text == "+0.500 (t 2.4, 95% CI [+0.10, +0.90], n 4)"
