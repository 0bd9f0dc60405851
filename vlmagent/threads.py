"""Torch threads that follow the CPUs this process can really use, while it runs.

PyTorch starts as many intra-op threads as the machine has cores and keeps that number.
On a busy machine that is the slow choice: every parallel op waits for its slowest
thread, and a thread that shares its core with another process gets half of it, so a
2-thread run beside ONE CPU-bound process ran at 33% of its quiet speed and beside two
at 13%, where 1 thread ran at 91% and 57% (``python bench/contention.py``, 2-core
machine, 2026-12-17). Nor does torch look at a cgroup CPU quota (a container given 2 of
a host's 64 cores starts 64 threads).

What this module does instead:

- **Usable CPUs**: the CPUs this process may run on (its affinity), capped by the
  cgroup quota (v2 ``cpu.max``, v1 ``cpu.cfs_quota_us``).
- **Adapting**: every :data:`INTERVAL` seconds (checked from the training and evaluation
  loops, :func:`adapt`), it reads how much of those CPUs *other* processes used
  (``/proc/stat`` minus this process's own CPU time) and runs on the CPUs left over:
  one thread fewer as soon as others take half a core, one more once they leave it
  (with a margin, so it does not flip back and forth). Quiet, nothing changes.
- **Who decides**: ``VLMAGENT_THREADS=N`` fixes N threads; ``OMP_NUM_THREADS`` set by the
  user also fixes the count (torch reads it); otherwise (``auto``) the count adapts.

A thread count change can change floating-point sums in the last bits, so a run whose
count changed is not bit-for-bit reproducible on resume (it is to ~1e-8); a fixed count
(``VLMAGENT_THREADS=2``) keeps it exact. Each update's count is in ``metrics.jsonl``
(``threads``).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from vlmagent.errors import VlmAgentError

#: Seconds between two looks at the machine's load.
INTERVAL = 2.0
#: Environment variable: ``auto`` (default) or a fixed thread count.
ENV_VAR = "VLMAGENT_THREADS"


def usable_cpus() -> int:
    """CPUs this process may run on: its affinity, capped by a cgroup CPU quota."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    quota = cgroup_cpu_quota()
    if quota is not None:
        n = min(n, max(1, math.ceil(quota - 1e-9)))
    return max(1, n)


def cgroup_cpu_quota() -> float | None:
    """The cgroup's CPU quota in CPUs (``cpu.max`` 200000/100000 -> 2.0), or None."""
    for path, parse in ((_cgroup_v2_dir(), _parse_cpu_max), ("/sys/fs/cgroup/cpu", _parse_v1)):
        if path is None:
            continue
        try:
            quota = parse(path)
        except (OSError, ValueError):
            continue
        if quota is not None:
            return quota
    return None


def _cgroup_v2_dir() -> str | None:
    try:
        with open("/proc/self/cgroup") as f:
            for line in f:
                if line.startswith("0::"):
                    return "/sys/fs/cgroup" + line[3:].strip().rstrip("/")
    except OSError:
        return None
    return None


def _parse_cpu_max(directory: str) -> float | None:
    with open(os.path.join(directory, "cpu.max")) as f:
        quota, period = f.read().split()[:2]
    return None if quota == "max" else int(quota) / int(period)


def _parse_v1(directory: str) -> float | None:
    with open(os.path.join(directory, "cpu.cfs_quota_us")) as f:
        quota = int(f.read())
    with open(os.path.join(directory, "cpu.cfs_period_us")) as f:
        period = int(f.read())
    return None if quota <= 0 else quota / period


def choose_threads(usable: int, others: float, current: int) -> int:
    """The thread count for ``usable`` CPUs of which other processes keep ``others`` busy.

    Fewer threads as soon as others take half a core (``usable - round(others)``); more
    only once others use under 0.3 of the core they would get back, so a load near the
    boundary does not make the count flip at every look.
    """
    down = usable - math.floor(others + 0.5)
    up = usable - math.floor(others + 0.7)
    if down < current:
        return max(1, down)
    if up > current:
        return min(usable, up)
    return current


class CpuMeter:
    """How many CPUs (of this process's affinity set) other processes used since the last
    reading: busy time in ``/proc/stat`` minus this process's own CPU time."""

    def __init__(self) -> None:
        try:
            self.cpus = sorted(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            self.cpus = list(range(os.cpu_count() or 1))
        self.hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
        self._last = self._sample()

    @property
    def available(self) -> bool:
        return self._last is not None

    def _sample(self) -> tuple[float, float, float] | None:
        """(wall seconds, busy CPU-seconds of our CPUs, our own CPU-seconds)."""
        try:
            with open("/proc/stat") as f:
                lines = f.read().splitlines()
        except OSError:
            return None
        wanted = {f"cpu{i}" for i in self.cpus}
        busy = 0
        for line in lines:
            name, _, rest = line.partition(" ")
            if name in wanted:
                # user nice system idle iowait irq softirq steal [guest guest_nice]: guest
                # time is already in user; steal is CPU the hypervisor gave to others.
                v = [int(x) for x in rest.split()[:8]]
                busy += v[0] + v[1] + v[2] + v[5] + v[6] + v[7]
        return time.monotonic(), busy / self.hz, time.process_time()

    def others(self) -> float | None:
        """CPUs other processes kept busy since the previous call (None: cannot tell)."""
        now = self._sample()
        last, self._last = self._last, now
        if now is None or last is None or now[0] - last[0] < 0.2:
            return None
        wall = now[0] - last[0]
        return max(0.0, ((now[1] - last[1]) - (now[2] - last[2])) / wall)


@dataclass
class ThreadChange:
    """One change of the thread count, as :class:`ThreadGovernor` reports it."""

    old: int
    new: int
    others: float
    usable: int

    @property
    def message(self) -> str:
        if self.new < self.old:
            return (f"note: other processes keep {self.others:.1f} of this process's "
                    f"{self.usable} CPUs busy: running on {self.new} torch thread"
                    f"{'s' if self.new != 1 else ''} instead of {self.old}")
        return (f"note: the machine is quieter (others use {self.others:.1f} CPUs): back to "
                f"{self.new} torch threads")


class ThreadGovernor:
    """Sets torch's intra-op thread count from the machine's load (see the module doc).

    ``adapt()`` is cheap (a clock read) between looks; call it from the main thread (an
    OpenMP thread count belongs to the thread that sets it). The count moves between 1
    and ``max_threads`` (default: the usable CPUs, or fewer if torch was set to fewer).
    """

    def __init__(self, max_threads: int | None = None, *, interval: float = INTERVAL,
                 notify: Callable[[ThreadChange], None] | None = None,
                 meter: CpuMeter | None = None) -> None:
        import torch

        # Never above the count torch was given (torch.set_num_threads by the caller).
        self.usable = max(1, int(max_threads or min(usable_cpus(), torch.get_num_threads())))
        self.interval = float(interval)
        self.notify = notify
        self.meter = meter if meter is not None else CpuMeter()
        self.changes: list[ThreadChange] = []
        self._next = time.monotonic() + self.interval
        if torch.get_num_threads() > self.usable:
            torch.set_num_threads(self.usable)
        self.current = int(torch.get_num_threads())

    def adapt(self) -> int:
        """Look at the load if :attr:`interval` has passed; returns the thread count."""
        now = time.monotonic()
        if now < self._next:
            return self.current
        self._next = now + self.interval
        others = self.meter.others()
        if others is None:
            return self.current
        # Only the CPUs of our affinity set count; a quota may allow fewer.
        free_usable = min(self.usable, len(self.meter.cpus))
        target = choose_threads(free_usable, others, self.current)
        if target != self.current:
            import torch

            change = ThreadChange(self.current, target, others, free_usable)
            torch.set_num_threads(target)
            self.current = target
            self.changes.append(change)
            if self.notify is not None:
                self.notify(change)
        return self.current


_governor: ThreadGovernor | None = None


def _print_change(change: ThreadChange) -> None:
    print(change.message, file=sys.stderr, flush=True)


def mode() -> str | int:
    """``"auto"``, or the fixed thread count (``VLMAGENT_THREADS=N``, or ``OMP_NUM_THREADS``
    when the user set it), or ``"torch"`` when ``VLMAGENT_THREADS=torch`` (torch's own
    choice, never changed: what vlmagent did before it adapted)."""
    raw = os.environ.get(ENV_VAR, "").strip().lower()
    if raw in ("", "auto"):
        omp = os.environ.get("OMP_NUM_THREADS", "").strip()
        return int(omp) if omp.isdigit() and int(omp) > 0 else "auto"
    if raw == "torch":
        return "torch"
    if raw.isdigit() and int(raw) > 0:
        return int(raw)
    raise VlmAgentError(f"{ENV_VAR}={raw!r}: use auto, torch or a positive thread count")


def configure(notify: Callable[[ThreadChange], None] | None = _print_change
              ) -> ThreadGovernor | None:
    """Apply :func:`mode` to this process (idempotent); returns the governor when the
    count adapts. A fixed count is set at once; ``auto`` caps torch's count at the usable
    CPUs and adapts from then on."""
    global _governor
    m = mode()
    if m == "torch":
        _governor = None
        return None
    import torch

    if isinstance(m, int):
        _governor = None
        if torch.get_num_threads() != m:
            torch.set_num_threads(m)
        return None
    if _governor is None:
        _governor = ThreadGovernor(notify=notify)
    return _governor


def adapt() -> None:
    """Let the governor look at the load (a no-op unless :func:`configure` set one up)."""
    if _governor is not None:
        _governor.adapt()


@contextlib.contextmanager
def adaptive() -> Iterator[ThreadGovernor | None]:
    """:func:`configure` for a library entry point (training, evaluation): inside the block
    the count follows :func:`mode`; after it torch's count is what it was before (unless a
    governor was already running, e.g. set up by the CLI, which then keeps running)."""
    import torch

    global _governor
    outer, before = _governor, torch.get_num_threads()
    governor = configure() if outer is None else outer
    try:
        yield governor
    finally:
        if outer is None:
            _governor = None
            if torch.get_num_threads() != before:
                torch.set_num_threads(before)
