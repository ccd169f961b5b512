"""Deadline pacing with an injected clock (no drift, missed deadlines skipped), stats, RT measures."""

from __future__ import annotations

import gc
import random
import sys

import pytest

from device.config import RealtimeConfig
from device.timing import DeadlinePacer, TimingStats, apply_realtime


class FakeClock:
    """Monotonic ns clock advanced by sleeps, spins (`tick_ns` per read) and simulated work."""

    def __init__(self, start: int = 5_000_000_000, tick_ns: int = 1_000, oversleep_ns: int = 0) -> None:
        self.t = start
        self.tick_ns = tick_ns
        self.oversleep_ns = oversleep_ns
        self.sleeps: list[float] = []
        self.reads = 0

    def __call__(self) -> int:
        self.reads += 1
        self.t += self.tick_ns
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += int(s * 1e9) + self.oversleep_ns

    def work(self, ns: int) -> None:
        self.t += ns


def test_absolute_deadlines_do_not_drift():
    clock = FakeClock(oversleep_ns=120_000)  # the OS wakes us 120 us late every time
    rng = random.Random(1)
    period = 1_000_000
    pacer = DeadlinePacer(period, spin_ns=200_000, clock=clock, sleep=clock.sleep)
    start = pacer.start_ns
    n = 5000
    for k in range(1, n + 1):
        wake = pacer.wait()
        assert pacer.deadline_ns == start + k * period  # the k-th deadline, exactly on the grid
        assert 0 <= wake - pacer.deadline_ns <= 2 * clock.tick_ns  # spun up to it, not slept past it
        clock.work(rng.randint(20_000, 600_000))  # variable compute
    assert pacer.missed == 0
    assert clock.t - start == pytest.approx(n * period, abs=period)  # no accumulated drift


def test_oversleep_larger_than_spin_is_late_but_never_drifts():
    clock = FakeClock(oversleep_ns=400_000)
    pacer = DeadlinePacer(1_000_000, spin_ns=100_000, clock=clock, sleep=clock.sleep)
    late = []
    for _ in range(100):
        wake = pacer.wait()
        late.append(wake - pacer.deadline_ns)
    assert all(290_000 <= x <= 310_000 for x in late)  # each one 300 us late, not growing
    assert pacer.deadline_ns == pacer.start_ns + 100 * 1_000_000


def test_missed_deadlines_are_skipped_and_counted():
    clock = FakeClock()
    pacer = DeadlinePacer(1_000_000, spin_ns=0, clock=clock, sleep=clock.sleep)
    pacer.wait()
    clock.work(3_500_000)  # a 3.5-period stall: deadlines 2, 3 and 4 have passed
    wake = pacer.wait()
    assert pacer.missed == 2  # 2 and 3 are dropped; 4 (the latest passed) runs at once, late
    assert pacer.index == 4 and pacer.deadline_ns == pacer.start_ns + 4_000_000
    assert 400_000 <= wake - pacer.deadline_ns <= 600_000
    pacer.wait()
    assert pacer.index == 5 and pacer.missed == 2  # back on the grid


def test_bad_period_rejected():
    with pytest.raises(ValueError, match="period_ns"):
        DeadlinePacer(0)


def test_timing_stats_percentiles():
    st = TimingStats()
    for i in range(1000):
        st.record(period_error_ns=i * 1000, compute_ns=(i % 100) * 1000, overrun=i >= 995)
    s = st.summary(missed_deadlines=2)
    assert s.cycles == 1000 and s.overruns == 5 and s.missed_deadlines == 2
    assert s.period_error_us["p50"] == pytest.approx(499.5)
    assert s.period_error_us["max"] == pytest.approx(999.0)
    assert s.compute_us["p99"] == pytest.approx(98.0, abs=0.1)
    assert "p99.9" in s.format() and s.as_dict()["compute_us"]["max"] == pytest.approx(99.0)


def test_apply_realtime_reports_instead_of_raising():
    gc.unfreeze()
    notes = apply_realtime(RealtimeConfig(cpu_affinity=(4096,), gc_freeze=True))
    assert any("cpu affinity not set" in n and "nproc" in n for n in notes)
    assert any("gc frozen" in n for n in notes)
    assert gc.get_freeze_count() > 0
    gc.unfreeze()
    before = sys.getswitchinterval()
    try:
        notes = apply_realtime(RealtimeConfig(gc_freeze=False, switch_interval_us=250.0))
        assert sys.getswitchinterval() == pytest.approx(250e-6)
        assert len(notes) == 1 and "switch interval" in notes[0]
    finally:
        sys.setswitchinterval(before)


def test_before_spin_runs_after_the_sleep_and_before_the_deadline():
    clock = FakeClock(tick_ns=500)
    pacer = DeadlinePacer(2_000_000, spin_ns=300_000, clock=clock, sleep=clock.sleep)
    seen = []

    def hook(deadline_ns: int) -> None:
        seen.append((deadline_ns, clock.t))
        clock.work(100_000)  # the hook's own work, shorter than the spin: no lateness

    for k in range(1, 6):
        wake = pacer.wait(hook)
        deadline, t_hook = seen[-1]
        assert deadline == pacer.deadline_ns == pacer.start_ns + k * 2_000_000
        assert deadline - 300_000 <= t_hook < deadline  # slept until the spin began, not past it
        assert 0 <= wake - deadline <= 2 * clock.tick_ns
    late = DeadlinePacer(1_000_000, spin_ns=100_000, clock=clock, sleep=clock.sleep)
    wake = late.wait(lambda d: clock.work(400_000))  # a hook running past the deadline is lateness
    assert wake - late.deadline_ns >= 300_000


def test_scheduling_state_restores_affinity_after_apply_realtime():
    import os

    if not hasattr(os, "sched_getaffinity"):
        pytest.skip("no CPU affinity on this OS")
    from device.timing import SchedulingState

    before = os.sched_getaffinity(0)
    saved = SchedulingState()
    notes = apply_realtime(RealtimeConfig(cpu_affinity=(min(before),), gc_freeze=False))
    try:
        assert any("cpu affinity set" in n for n in notes)
        assert os.sched_getaffinity(0) == {min(before)}
    finally:
        saved.restore()
    assert os.sched_getaffinity(0) == before


def test_set_thread_fifo_reports_instead_of_raising():
    from device.timing import set_thread_fifo

    note = set_thread_fifo(2**31 - 7, 5)  # no such thread
    assert "SCHED_FIFO not set" in note
