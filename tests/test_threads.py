"""The torch thread count that follows the machine's load (vlmagent.threads)."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
import torch

from vlmagent import threads
from vlmagent.errors import VlmAgentError


@pytest.mark.parametrize(
    ("usable", "others", "current", "expected"),
    [
        (2, 0.0, 2, 2),    # quiet: keep
        (2, 0.3, 2, 2),    # a little background load: keep
        (2, 0.5, 2, 1),    # half a core taken: one thread fewer
        (2, 1.0, 2, 1),    # one CPU-bound process
        (2, 1.9, 2, 1),    # two: never below 1
        (2, 0.4, 1, 1),    # not quiet enough to go back up (margin)
        (2, 0.2, 1, 2),    # quiet again: back up
        (8, 2.6, 8, 5),    # 3 cores busy
        (8, 2.6, 5, 5),
        (8, 1.2, 5, 7),    # others left: up, to what is free
        (1, 1.0, 1, 1),
    ],
    ids=lambda v: str(v),
)
def test_choose_threads(usable, others, current, expected) -> None:
    assert threads.choose_threads(usable, others, current) == expected


def test_cgroup_quota_files(tmp_path) -> None:
    (tmp_path / "cpu.max").write_text("150000 100000\n")
    assert threads._parse_cpu_max(str(tmp_path)) == 1.5
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert threads._parse_cpu_max(str(tmp_path)) is None
    (tmp_path / "cpu.cfs_quota_us").write_text("300000\n")
    (tmp_path / "cpu.cfs_period_us").write_text("100000\n")
    assert threads._parse_v1(str(tmp_path)) == 3.0
    (tmp_path / "cpu.cfs_quota_us").write_text("-1\n")
    assert threads._parse_v1(str(tmp_path)) is None


def test_usable_cpus_is_within_the_affinity_set() -> None:
    import os

    assert 1 <= threads.usable_cpus() <= len(os.sched_getaffinity(0))


@pytest.mark.parametrize(("value", "omp", "expected"),
                         [("", "", "auto"), ("auto", "", "auto"), ("3", "", 3),
                          ("torch", "", "torch"), ("", "2", 2), ("auto", "1", 1)])
def test_mode(monkeypatch, value, omp, expected) -> None:
    monkeypatch.setenv(threads.ENV_VAR, value)
    monkeypatch.setenv("OMP_NUM_THREADS", omp)
    assert threads.mode() == expected


def test_a_bad_mode_is_a_user_error(monkeypatch) -> None:
    monkeypatch.setenv(threads.ENV_VAR, "many")
    with pytest.raises(VlmAgentError, match="VLMAGENT_THREADS"):
        threads.mode()


class _Load:
    """A meter that reports a given load."""

    cpus = [0, 1]

    def __init__(self, others: float) -> None:
        self.value = others

    def others(self) -> float:
        return self.value


def test_the_governor_drops_a_thread_under_load_and_takes_it_back() -> None:
    before = torch.get_num_threads()
    load = _Load(0.0)
    seen = []
    try:
        torch.set_num_threads(2)
        gov = threads.ThreadGovernor(2, interval=0.0, notify=seen.append, meter=load)
        assert gov.adapt() == 2
        load.value = 1.0
        assert gov.adapt() == 1 and torch.get_num_threads() == 1
        load.value = 0.4
        assert gov.adapt() == 1
        load.value = 0.05
        assert gov.adapt() == 2 and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert [(c.old, c.new) for c in seen] == [(2, 1), (1, 2)]
    assert "1 torch thread instead of 2" in seen[0].message


def test_the_governor_never_goes_above_the_count_it_was_given() -> None:
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        gov = threads.ThreadGovernor(interval=0.0, meter=_Load(0.0))
        assert gov.usable == 1 and gov.adapt() == 1
    finally:
        torch.set_num_threads(before)


def test_adaptive_restores_the_count_and_a_fixed_mode_sets_it(monkeypatch) -> None:
    before = torch.get_num_threads()
    monkeypatch.setenv(threads.ENV_VAR, "1")
    with threads.adaptive() as gov:
        assert gov is None and torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    monkeypatch.setenv(threads.ENV_VAR, "torch")
    with threads.adaptive() as gov:
        assert gov is None and torch.get_num_threads() == before


@pytest.mark.slow
@pytest.mark.skipif(threads.usable_cpus() < 2 or not threads.CpuMeter().available,
                    reason="needs 2 CPUs and /proc/stat")
def test_a_real_cpu_bound_process_takes_a_thread_away() -> None:
    """One busy-looping process on every CPU but one: the meter sees it, the governor
    leaves that CPU to it."""
    n = threads.usable_cpus()
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n - 1)]
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(n)
        time.sleep(0.5)
        meter = threads.CpuMeter()
        gov = threads.ThreadGovernor(n, interval=0.0, meter=meter)
        time.sleep(1.5)
        others = meter.others()
        assert others is not None and others > n - 1.5
        meter.others()  # a fresh window for the governor
        time.sleep(1.0)
        assert gov.adapt() < n
    finally:
        for h in hogs:
            h.kill()
        torch.set_num_threads(before)
