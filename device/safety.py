"""Safety supervisor: the device lifecycle and the safe state, as a pure clock-injected state machine.

Lifecycle (like ros2_control): ``CONFIGURED -> ARMED -> RUNNING -> (STOPPING ->) ARMED``; any fault
moves to ``FAULT``, which is latched until an explicit `reset()` (back to ``CONFIGURED``).

Safe state: command 0 and Valve = 0 (vent). Every fault yields the safe state in the same `update()`
call that sees it, so the command frame of that very control period already vents. Outside RUNNING /
STOPPING the output is always the safe state.

All times are integer nanoseconds from the caller's monotonic clock; nothing here reads a clock.
Commands are actuator activations in 0..1.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import IntEnum
from typing import Optional

from device.config import SafetyConfig

__all__ = [
    "CycleInputs",
    "McuState",
    "SafetySupervisor",
    "State",
    "Transition",
    "WindowCounter",
    "first_limit_violation",
    "first_non_finite",
]


class State(IntEnum):
    """Lifecycle state; the value is what PC_HEARTBEAT.PcState carries."""

    CONFIGURED = 0
    ARMED = 1
    RUNNING = 2
    STOPPING = 3
    FAULT = 4


class McuState(IntEnum):
    """MCU_STATUS.McuState values (INTERFACES.md §1)."""

    BOOT = 0
    READY = 1
    ACTIVE = 2
    VENTED = 3
    FAULT = 4


@dataclass(frozen=True)
class Transition:
    """One lifecycle transition, for the `/safety/state` log topic."""

    t_ns: int
    from_state: State
    to_state: State
    reason: str


@dataclass
class CycleInputs:
    """What the supervisor sees in one control period (reused by the loop; fields SI / ns).

    `e2e_errors`, `bus_errors` count the events the supervisor has not seen yet: the loop zeroes them after
    each `update()`, so a bus error of a send (after that period's update) counts in the next period's; the
    bus-error budget covers receiving and sending alike. `non_finite` / `out_of_range` name the
    first offending quantity (None when all fine). `policy_error` is the exception text, if any.
    """

    now_ns: int = 0
    last_sample_ns: Optional[int] = None
    last_mcu_status_ns: Optional[int] = None
    mcu_state: Optional[int] = None
    mcu_reset_count: Optional[int] = None
    e2e_errors: int = 0
    bus_errors: int = 0
    overrun: bool = False
    estop: bool = False
    non_finite: Optional[str] = None
    out_of_range: Optional[str] = None
    policy_error: Optional[str] = None
    raw_command: float = 0.0


class WindowCounter:
    """Events in a sliding time window; `exceeded` once more than `budget` fall inside it."""

    __slots__ = ("_events", "_total", "budget", "window_ns")

    def __init__(self, window_s: float, budget: int) -> None:
        self.window_ns = int(window_s * 1e9)
        self.budget = budget
        self._events: deque[tuple[int, int]] = deque()
        self._total = 0

    def add(self, t_ns: int, n: int = 1) -> int:
        """Record `n` events at `t_ns`; returns the count inside the window ending at `t_ns`."""
        if not n and not self._total:
            return 0
        if n:
            self._events.append((t_ns, n))
            self._total += n
        ev = self._events
        horizon = t_ns - self.window_ns
        while ev and ev[0][0] <= horizon:
            self._total -= ev.popleft()[1]
        return self._total

    def exceeded(self) -> bool:
        return self._total > self.budget

    def clear(self) -> None:
        self._events.clear()
        self._total = 0


def first_non_finite(values: dict[str, float]) -> Optional[str]:
    """Name of the first NaN/inf value, or None."""
    for name, v in values.items():
        if not math.isfinite(v):
            return name
    return None


def first_limit_violation(values: dict[str, float], limits: dict[str, tuple[float, float]]) -> Optional[str]:
    """`"name=value outside [lo, hi]"` for the first value outside its configured limits, or None."""
    for name, (lo, hi) in limits.items():
        v = values.get(name)
        if v is not None and not (lo <= v <= hi):
            return f"{name}={v:.4g} outside [{lo:g}, {hi:g}]"
    return None


def _mcu_name(value: int) -> str:
    try:
        return McuState(value).name
    except ValueError:
        return f"unknown ({value})"


class SafetySupervisor:
    """Lifecycle + safe-state shaping of the policy command (clamp, rate limit, soft start, fade-out)."""

    def __init__(self, cfg: SafetyConfig, period_s: float) -> None:
        self.cfg = cfg
        self.period_ns = int(round(period_s * 1e9))
        self.state = State.CONFIGURED
        self.reason = "startup"
        self.transitions: list[Transition] = []
        self.command = 0.0
        self.valve = 0
        self.fault_count = 0
        self._e2e = WindowCounter(cfg.e2e_error_window_s, cfg.e2e_error_budget)
        self._bus = WindowCounter(cfg.bus_error_window_s, cfg.bus_error_budget)
        self._overruns = WindowCounter(cfg.overrun_window_s, cfg.overrun_burst - 1)
        self._t_start = 0
        self._t_stop = 0
        self._fade_from = 0.0
        self._last_ns: Optional[int] = None
        self._reset_count: Optional[int] = None
        self._stale_ns = int(cfg.stale_timeout_s * 1e9)
        self._heartbeat_ns = int(cfg.heartbeat_timeout_s * 1e9)
        self._grace_ns = int(cfg.mcu_active_grace_s * 1e9)

    # ---------------------------------------------------------------- lifecycle requests
    def _go(self, t_ns: int, to: State, reason: str) -> None:
        if to is self.state:
            return
        self.transitions.append(Transition(t_ns, self.state, to, reason))
        self.state = to
        self.reason = reason

    def health_problem(self, inp: CycleInputs) -> Optional[str]:
        """Why arming is not allowed now (None when sensors and MCU are fresh and healthy)."""
        now = inp.now_ns
        if inp.last_sample_ns is None or now - inp.last_sample_ns > self._stale_ns:
            return "no fresh consistent sensor sample"
        if inp.last_mcu_status_ns is None or now - inp.last_mcu_status_ns > self._heartbeat_ns:
            return "no MCU_STATUS heartbeat"
        if inp.mcu_state == McuState.FAULT:
            return "MCU reports fault"
        if inp.non_finite or inp.out_of_range or inp.policy_error:
            return "sensor or policy values invalid"
        return None

    def arm(self, inp: CycleInputs) -> bool:
        """CONFIGURED -> ARMED if healthy; returns whether the supervisor is now ARMED."""
        if self.state is State.CONFIGURED and self.health_problem(inp) is None:
            self._go(inp.now_ns, State.ARMED, "armed")
            self._reset_count = inp.mcu_reset_count
        return self.state is State.ARMED

    def start(self, inp: CycleInputs) -> bool:
        """ARMED -> RUNNING (soft start begins now) if healthy; returns whether now RUNNING."""
        if self.state is State.ARMED and self.health_problem(inp) is None:
            self._go(inp.now_ns, State.RUNNING, "started")
            self._t_start = inp.now_ns
            self.command = 0.0
        return self.state is State.RUNNING

    def stop(self, t_ns: int) -> None:
        """RUNNING -> STOPPING: fade the command out, then vent and return to ARMED."""
        if self.state is State.RUNNING:
            self._go(t_ns, State.STOPPING, "stop requested")
            self._t_stop = t_ns
            self._fade_from = self.command

    def fault(self, t_ns: int, reason: str) -> None:
        """Enter FAULT (latched) now; output becomes the safe state immediately."""
        if self.state is not State.FAULT:
            self.fault_count += 1
            self._go(t_ns, State.FAULT, reason)
        self.command = 0.0
        self.valve = 0

    def reset(self, t_ns: int) -> bool:
        """Explicit fault reset: FAULT -> CONFIGURED, error windows cleared. Returns True if reset."""
        if self.state is not State.FAULT:
            return False
        self._e2e.clear()
        self._bus.clear()
        self._overruns.clear()
        self._go(t_ns, State.CONFIGURED, "fault reset")
        return True

    # ---------------------------------------------------------------- per-cycle evaluation
    def _detect(self, inp: CycleInputs) -> Optional[str]:
        """The first fault condition present this cycle, or None."""
        now = inp.now_ns
        if inp.estop:
            return "e-stop requested"
        if inp.mcu_state == McuState.FAULT:
            return "e-stop: MCU reports fault state"
        # (`WindowCounter.add` returns at once for no new event on an empty window)
        if self._e2e.add(now, inp.e2e_errors) > self._e2e.budget:
            return f"E2E errors: more than {self._e2e.budget} CRC/counter errors in {self.cfg.e2e_error_window_s:g} s"
        if self._bus.add(now, inp.bus_errors) > self._bus.budget:
            return f"bus errors: more than {self._bus.budget} in {self.cfg.bus_error_window_s:g} s"
        if self._overruns.add(now, 1 if inp.overrun else 0) > self._overruns.budget:
            return f"overrun burst: {self.cfg.overrun_burst} overruns within {self.cfg.overrun_window_s:g} s"
        if inp.non_finite is not None:
            return f"non-finite value: {inp.non_finite}"
        if inp.policy_error is not None:
            return f"policy error: {inp.policy_error}"
        if inp.out_of_range is not None:
            return f"sensor out of range: {inp.out_of_range}"
        if self.state is not State.CONFIGURED:
            if inp.last_sample_ns is None or now - inp.last_sample_ns > self._stale_ns:
                return f"stale sensors: no consistent sample for > {self.cfg.stale_timeout_s * 1e3:g} ms"
            if inp.last_mcu_status_ns is None or now - inp.last_mcu_status_ns > self._heartbeat_ns:
                return f"MCU heartbeat lost: no MCU_STATUS for > {self.cfg.heartbeat_timeout_s * 1e3:g} ms"
            if (
                self.state is not State.ARMED
                and inp.mcu_state is not None
                and inp.mcu_state != McuState.ACTIVE
                and now - self._t_start > self._grace_ns
            ):
                return f"MCU not driving: McuState {_mcu_name(inp.mcu_state)} while {self.state.name}"
            if (
                self._reset_count is not None
                and inp.mcu_reset_count is not None
                and inp.mcu_reset_count != self._reset_count
            ):
                return f"MCU reset detected (ResetCount {self._reset_count} -> {inp.mcu_reset_count})"
        return None

    def update(self, inp: CycleInputs) -> tuple[float, int]:
        """Evaluate faults and shape the command for this period; returns (command 0..1, valve 0|1)."""
        now = inp.now_ns
        if self.state is not State.FAULT:
            reason = self._detect(inp)
            if reason is not None:
                self.fault(now, reason)
        dt_ns = self.period_ns if self._last_ns is None else max(0, now - self._last_ns)
        self._last_ns = now
        state = self.state
        if state is not State.RUNNING and state is not State.STOPPING:
            self.command = 0.0
            self.valve = 0
            return 0.0, 0
        cfg = self.cfg
        raw = inp.raw_command
        target = cfg.command_min if raw < cfg.command_min else (cfg.command_max if raw > cfg.command_max else raw)
        if cfg.soft_start_s > 0:
            ramp = (now - self._t_start) / (cfg.soft_start_s * 1e9)
            if ramp < 1.0:
                target *= max(ramp, 0.0)
        if state is State.STOPPING:
            frac = 1.0 if cfg.fade_out_s <= 0 else (now - self._t_stop) / (cfg.fade_out_s * 1e9)
            if frac >= 1.0:
                self._go(now, State.ARMED, "stopped")
                self.command = 0.0
                self.valve = 0
                return 0.0, 0
            ceiling = self._fade_from * (1.0 - frac)
            if target > ceiling:
                target = ceiling
        step = cfg.max_rate_per_s * dt_ns * 1e-9
        prev = self.command
        if target > prev + step:
            target = prev + step
        elif target < prev - step:
            target = prev - step
        self.command = target
        self.valve = 1
        return target, 1
