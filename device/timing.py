"""Cycle timing: absolute-deadline pacing, timing statistics and optional OS real-time measures.

Deadlines are ``t0 + k * period`` on the `time.monotonic_ns` clock (ns), so errors never accumulate
(no drift). The pacer sleeps until `spin_ns` before a deadline and then busy-waits for the rest.
Clock and sleep are injectable so the schedule is unit-testable without wall time.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass

from device.config import RealtimeConfig

__all__ = ["DeadlinePacer", "SchedulingState", "TimingStats", "TimingSummary", "apply_realtime", "set_thread_fifo"]


class DeadlinePacer:
    """Absolute deadlines ``start_ns + k * period_ns``.

    `wait()` blocks until the next deadline and returns the wake time. If the caller is already a
    whole period or more behind, the older passed deadlines are counted as missed (`missed`) and the
    cycle runs at once for the latest passed one, instead of bursting to catch up; the grid itself
    never shifts.
    """

    def __init__(
        self,
        period_ns: int,
        start_ns: int | None = None,
        spin_ns: int = 300_000,
        clock: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        self.period_ns = period_ns
        self.spin_ns = spin_ns
        self._clock = clock
        self._sleep = sleep
        self.start_ns = clock() if start_ns is None else start_ns
        self.index = 0  # index of the deadline returned by the last wait()
        self.deadline_ns = self.start_ns
        self.missed = 0

    def next_deadline(self) -> int:
        return self.start_ns + (self.index + 1) * self.period_ns

    def wait(self, before_spin: Callable[[int], None] | None = None) -> int:
        """Block until the next deadline; returns the clock value at wake-up (ns).

        Sleeps until `spin_ns` before the deadline, then calls `before_spin(deadline_ns)` if given
        (the loop closes the log writer's window and warms its hot path there), then busy-waits to
        the deadline. Its time is not lateness unless it runs past the deadline.
        """
        clock = self._clock
        k = self.index + 1
        deadline = self.start_ns + k * self.period_ns
        now = clock()
        if now >= deadline + self.period_ns:  # late by a whole period or more: skip missed ticks
            skipped = (now - deadline) // self.period_ns
            self.missed += skipped
            k += skipped
            deadline = self.start_ns + k * self.period_ns
        remaining = deadline - now - self.spin_ns
        if remaining > 0:
            self._sleep(remaining * 1e-9)
        if before_spin is not None:
            before_spin(deadline)
        now = clock()
        while now < deadline:
            now = clock()
        self.index = k
        self.deadline_ns = deadline
        return now


@dataclass(frozen=True)
class TimingSummary:
    """Timing statistics of a run, µs. `period_error` is wake-up lateness behind each deadline."""

    cycles: int
    overruns: int
    missed_deadlines: int
    period_error_us: dict[str, float]
    compute_us: dict[str, float]

    def as_dict(self) -> dict:
        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "missed_deadlines": self.missed_deadlines,
            "period_error_us": self.period_error_us,
            "compute_us": self.compute_us,
        }

    def format(self) -> str:
        def row(name: str, d: dict[str, float]) -> str:
            return f"{name:<16} " + "  ".join(f"{k}={v:8.1f}" for k, v in d.items())

        return "\n".join(
            [
                f"cycles={self.cycles} overruns={self.overruns} missed_deadlines={self.missed_deadlines}",
                row("period error us", self.period_error_us),
                row("compute us", self.compute_us),
            ]
        )


def _percentiles(values: array) -> dict[str, float]:
    import numpy as np

    if len(values) == 0:
        return {"p50": float("nan"), "p99": float("nan"), "p99.9": float("nan"), "max": float("nan")}
    a = np.frombuffer(values, dtype=np.float64)
    p50, p99, p999 = np.percentile(a, [50.0, 99.0, 99.9])
    return {"p50": float(p50), "p99": float(p99), "p99.9": float(p999), "max": float(a.max())}


class TimingStats:
    """Per-cycle period error and compute latency (µs), appended in O(1) to flat double arrays."""

    __slots__ = ("compute_us", "overruns", "period_error_us")

    def __init__(self) -> None:
        self.period_error_us = array("d")
        self.compute_us = array("d")
        self.overruns = 0

    def record(self, period_error_ns: int, compute_ns: int, overrun: bool) -> None:
        self.period_error_us.append(period_error_ns * 1e-3)
        self.compute_us.append(compute_ns * 1e-3)
        if overrun:
            self.overruns += 1

    def summary(self, missed_deadlines: int = 0) -> TimingSummary:
        return TimingSummary(
            cycles=len(self.compute_us),
            overruns=self.overruns,
            missed_deadlines=missed_deadlines,
            period_error_us=_percentiles(self.period_error_us),
            compute_us=_percentiles(self.compute_us),
        )


class SchedulingState:
    """The calling thread's scheduling policy, priority and CPU affinity, saved so that `restore()` can
    undo `apply_realtime` when a run ends (the thread may go on with other work, e.g. in a benchmark)."""

    def __init__(self) -> None:
        self.policy = self.priority = None
        self.affinity = None
        try:
            self.policy = os.sched_getscheduler(0)
            self.priority = os.sched_getparam(0).sched_priority
        except (OSError, AttributeError):
            pass
        try:
            self.affinity = os.sched_getaffinity(0)
        except (OSError, AttributeError):
            pass

    def restore(self) -> None:
        """Back to the saved policy and affinity (best effort, never raises)."""
        try:
            if self.policy is not None and os.sched_getscheduler(0) != self.policy:
                os.sched_setscheduler(0, self.policy, os.sched_param(self.priority or 0))
        except (OSError, AttributeError):
            pass
        try:
            if self.affinity is not None and os.sched_getaffinity(0) != self.affinity:
                os.sched_setaffinity(0, self.affinity)
        except (OSError, AttributeError, ValueError):
            pass


def set_thread_fifo(native_id: int, priority: int) -> str:
    """Put another thread (its `threading.Thread.native_id`) under SCHED_FIFO `priority` (Linux).
    Returns a note saying what was done or why not (never raises). For benchmark stand-ins of other
    hardware (an emulated MCU thread) that must not lose the CPU to unrelated load."""
    try:
        os.sched_setscheduler(native_id, os.SCHED_FIFO, os.sched_param(priority))
        return f"thread {native_id}: SCHED_FIFO priority {priority}"
    except (OSError, AttributeError, ValueError) as exc:
        return f"thread {native_id}: SCHED_FIFO not set ({exc}); needs CAP_SYS_NICE or an rtprio limit"


_MCL_CURRENT = 1
_MCL_FUTURE = 2


def apply_realtime(cfg: RealtimeConfig) -> list[str]:
    """Apply the configured OS measures where permitted; returns one message per measure tried.

    Never raises: a measure the OS refuses is reported (with what to do) and skipped.
    """
    notes: list[str] = []
    if cfg.cpu_affinity:
        try:
            os.sched_setaffinity(0, set(cfg.cpu_affinity))
            notes.append(f"cpu affinity set to {sorted(cfg.cpu_affinity)}")
        except (OSError, AttributeError, ValueError) as exc:
            notes.append(f"cpu affinity not set ({exc}); check realtime.cpu_affinity against `nproc`")
    if cfg.sched_fifo_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.sched_fifo_priority))
            notes.append(f"SCHED_FIFO priority {cfg.sched_fifo_priority}")
        except (PermissionError, OSError, AttributeError) as exc:
            notes.append(
                f"SCHED_FIFO not permitted ({exc}); run with CAP_SYS_NICE or set an rtprio limit "
                "(/etc/security/limits.conf), or set realtime.sched_fifo_priority: 0"
            )
    if cfg.mlockall:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
                err = ctypes.get_errno()
                raise OSError(err, os.strerror(err))
            notes.append("memory locked (mlockall)")
        except (OSError, AttributeError) as exc:
            notes.append(
                f"mlockall not permitted ({exc}); raise `ulimit -l` or grant CAP_IPC_LOCK, "
                "or set realtime.mlockall: false"
            )
    sys.setswitchinterval(cfg.switch_interval_us * 1e-6)
    notes.append(f"GIL switch interval {cfg.switch_interval_us:g} us (other threads yield sooner)")
    if cfg.gc_freeze:
        gc.collect()
        gc.freeze()
        notes.append(f"gc frozen ({gc.get_freeze_count()} objects moved to the permanent generation)")
    return notes
