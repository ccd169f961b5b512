"""Safety supervisor: every lifecycle transition and fault, with an injected clock (pure, no bus)."""

from __future__ import annotations

import dataclasses

import pytest

from device.config import SafetyConfig
from device.safety import (
    CycleInputs,
    McuState,
    SafetySupervisor,
    State,
    WindowCounter,
    first_limit_violation,
    first_non_finite,
)

MS = 1_000_000
PERIOD = 2 * MS


def healthy(now: int, raw: float = 0.0, **kw) -> CycleInputs:
    inp = CycleInputs(
        now_ns=now,
        last_sample_ns=now,
        last_mcu_status_ns=now,
        mcu_state=McuState.ACTIVE,
        mcu_reset_count=0,
        raw_command=raw,
    )
    return dataclasses.replace(inp, **kw)


def running(cfg: SafetyConfig | None = None, t: int = 0) -> SafetySupervisor:
    s = SafetySupervisor(cfg or SafetyConfig(soft_start_s=0.0), PERIOD * 1e-9)
    assert s.arm(healthy(t))
    assert s.start(healthy(t))
    s.update(healthy(t))
    return s


def test_lifecycle_configured_armed_running_stopping_armed():
    s = SafetySupervisor(SafetyConfig(soft_start_s=0.0, fade_out_s=0.01, max_rate_per_s=1000), 0.002)
    assert s.state is State.CONFIGURED
    assert s.update(healthy(0, raw=1.0)) == (0.0, 0)  # not running: safe output
    assert s.arm(healthy(0)) and s.state is State.ARMED
    assert s.update(healthy(PERIOD, raw=1.0)) == (0.0, 0)  # armed still vents
    assert s.start(healthy(2 * PERIOD)) and s.state is State.RUNNING
    cmd, valve = s.update(healthy(3 * PERIOD, raw=0.7))
    assert valve == 1 and cmd == pytest.approx(0.7)
    s.stop(4 * PERIOD)
    assert s.state is State.STOPPING
    cmd, valve = s.update(healthy(5 * PERIOD, raw=0.7))  # 2 ms into a 10 ms fade from 0.7
    assert valve == 1 and cmd == pytest.approx(0.7 * (1 - 0.2))
    cmd, valve = s.update(healthy(4 * PERIOD + 10 * MS, raw=0.7))
    assert (cmd, valve) == (0.0, 0) and s.state is State.ARMED
    assert [t.to_state for t in s.transitions] == [State.ARMED, State.RUNNING, State.STOPPING, State.ARMED]


def test_arm_refused_without_fresh_sample_or_heartbeat():
    s = SafetySupervisor(SafetyConfig(), 0.002)
    assert not s.arm(healthy(100 * MS, last_sample_ns=None))
    assert not s.arm(healthy(100 * MS, last_sample_ns=50 * MS))  # 50 ms old > 20 ms stale timeout
    assert not s.arm(healthy(100 * MS, last_mcu_status_ns=None))
    assert not s.arm(healthy(100 * MS, mcu_state=McuState.FAULT))
    assert not s.arm(healthy(100 * MS, non_finite="x"))
    assert s.state is State.CONFIGURED
    assert s.arm(healthy(100 * MS))
    assert not s.start(healthy(101 * MS, last_sample_ns=0))
    assert s.state is State.ARMED


def test_clamp_and_rate_limit():
    s = running(SafetyConfig(soft_start_s=0.0, max_rate_per_s=50.0))  # 0.1 per 2 ms period
    t = 0
    outs = []
    for _ in range(12):
        t += PERIOD
        outs.append(s.update(healthy(t, raw=5.0))[0])  # clamped to 1.0, rate-limited on the way
    assert outs[0] == pytest.approx(0.1)
    assert all(b - a <= 0.1 + 1e-9 for a, b in zip(outs, outs[1:]))
    assert outs[-1] == pytest.approx(1.0)
    t += PERIOD
    assert s.update(healthy(t, raw=-3.0))[0] == pytest.approx(0.9)  # down, also rate-limited
    s2 = running(SafetyConfig(soft_start_s=0.0, max_rate_per_s=1e6, command_max=0.6, command_min=0.1))
    assert s2.update(healthy(PERIOD, raw=0.9))[0] == pytest.approx(0.6)
    assert s2.update(healthy(2 * PERIOD, raw=-1.0))[0] == pytest.approx(0.1)


def test_soft_start_ramp():
    s = SafetySupervisor(SafetyConfig(soft_start_s=0.1, max_rate_per_s=1e6), 0.002)
    s.arm(healthy(0))
    s.start(healthy(0))
    assert s.update(healthy(50 * MS, raw=1.0))[0] == pytest.approx(0.5)
    assert s.update(healthy(100 * MS, raw=1.0))[0] == pytest.approx(1.0)
    assert s.update(healthy(200 * MS, raw=1.0))[0] == pytest.approx(1.0)


FAULT_CASES = {
    "estop": (dict(estop=True), "e-stop requested"),
    "mcu_fault": (dict(mcu_state=McuState.FAULT), "MCU reports fault"),
    "nan": (dict(non_finite="cable_force"), "non-finite value: cable_force"),
    "policy": (dict(policy_error="PolicyError: boom"), "policy error: PolicyError: boom"),
    "range": (dict(out_of_range="orthosis_angle=1.2 outside [-0.9, 0.7]"), "sensor out of range"),
    "stale": (dict(last_sample_ns=0), "stale sensors"),
    "heartbeat": (dict(last_mcu_status_ns=0), "MCU heartbeat lost"),
    "mcu_reset": (dict(mcu_reset_count=1), "MCU reset detected"),
    "mcu_vented": (dict(mcu_state=McuState.VENTED), "MCU not driving: McuState VENTED"),
}


@pytest.mark.parametrize("case", sorted(FAULT_CASES))
def test_each_fault_gives_safe_state_in_the_same_period_and_latches(case):
    kw, reason = FAULT_CASES[case]
    s = running(SafetyConfig(soft_start_s=0.0, max_rate_per_s=1e6))
    t = 200 * MS
    assert s.update(healthy(t, raw=0.8)) == (pytest.approx(0.8), 1)
    t += PERIOD
    assert s.update(healthy(t, raw=0.8, **kw)) == (0.0, 0)  # this very period vents
    assert s.state is State.FAULT and reason in s.reason
    assert s.transitions[-1].to_state is State.FAULT and reason in s.transitions[-1].reason
    for _ in range(5):  # healthy again: still latched
        t += PERIOD
        assert s.update(healthy(t, raw=0.8)) == (0.0, 0)
    assert not s.arm(healthy(t)) and s.state is State.FAULT
    assert s.reset(t) and s.state is State.CONFIGURED
    rc = kw.get("mcu_reset_count", 0)  # after a reset the new ResetCount is the baseline
    assert s.arm(healthy(t, mcu_reset_count=rc)) and s.start(healthy(t, mcu_reset_count=rc))
    assert s.update(healthy(t + PERIOD, raw=0.3, mcu_reset_count=rc))[1] == 1


def test_e2e_budget_window():
    cfg = SafetyConfig(e2e_error_budget=3, e2e_error_window_s=0.1)
    s = running(cfg)
    t = 0
    for _ in range(3):  # 3 errors in the window: tolerated
        t += PERIOD
        s.update(healthy(t, e2e_errors=1))
    assert s.state is State.RUNNING
    t += 101 * MS  # the window slides past them
    s.update(healthy(t, e2e_errors=3))
    assert s.state is State.RUNNING
    t += PERIOD
    s.update(healthy(t, e2e_errors=1))  # 4 within 100 ms
    assert s.state is State.FAULT and "E2E errors" in s.reason


def test_bus_errors_and_overrun_burst():
    s = running(SafetyConfig(bus_error_budget=0))
    s.update(healthy(PERIOD, bus_errors=1))
    assert s.state is State.FAULT and "bus errors" in s.reason
    s = running(SafetyConfig(overrun_burst=3, overrun_window_s=0.01))
    t = 0
    for k in range(20):  # isolated overruns every 10 periods: fine
        t += PERIOD
        s.update(healthy(t, overrun=(k % 10 == 0)))
    assert s.state is State.RUNNING
    for _ in range(3):
        t += PERIOD
        s.update(healthy(t, overrun=True))
    assert s.state is State.FAULT and "overrun burst" in s.reason


def test_mcu_not_active_grace_after_start():
    s = SafetySupervisor(SafetyConfig(mcu_active_grace_s=0.05), 0.002)
    s.arm(healthy(0, mcu_state=McuState.READY))
    s.start(healthy(0, mcu_state=McuState.READY))
    s.update(healthy(20 * MS, mcu_state=McuState.READY))  # MCU still switching on: allowed
    assert s.state is State.RUNNING
    s.update(healthy(60 * MS, mcu_state=McuState.READY))
    assert s.state is State.FAULT and "MCU not driving" in s.reason


def test_stale_and_heartbeat_ignored_while_configured():
    s = SafetySupervisor(SafetyConfig(), 0.002)
    s.update(healthy(10**9, last_sample_ns=None, last_mcu_status_ns=None))
    assert s.state is State.CONFIGURED  # nothing received yet is not a fault: we simply never arm
    s.update(healthy(10**9, estop=True))
    assert s.state is State.FAULT  # but an e-stop faults in any state


def test_fault_from_stopping_and_reset_only_from_fault():
    s = running(SafetyConfig(soft_start_s=0.0, fade_out_s=1.0))
    s.update(healthy(PERIOD, raw=1.0))
    s.stop(2 * PERIOD)
    s.update(healthy(3 * PERIOD, raw=1.0))
    assert s.state is State.STOPPING
    assert not s.reset(3 * PERIOD)
    assert s.update(healthy(4 * PERIOD, estop=True)) == (0.0, 0)
    assert s.state is State.FAULT


def test_window_counter_and_value_checks():
    w = WindowCounter(0.01, 2)
    assert w.add(0, 2) == 2 and not w.exceeded()
    assert w.add(5 * MS, 1) == 3 and w.exceeded()
    assert w.add(10 * MS + 1, 0) == 1  # the first two slid out
    assert first_non_finite({"a": 1.0, "b": float("nan")}) == "b"
    assert first_non_finite({"a": float("inf")}) == "a"
    assert first_non_finite({"a": 0.0}) is None
    lim = {"x": (-1.0, 1.0)}
    assert first_limit_violation({"x": 0.5}, lim) is None
    assert "x=1.5" in first_limit_violation({"x": 1.5}, lim)
    assert first_limit_violation({"y": 9.0}, lim) is None


def _in_state(state: State) -> tuple[SafetySupervisor, int]:
    """A supervisor brought to `state` through the public lifecycle, and the time (ns) it is at."""
    s = SafetySupervisor(SafetyConfig(soft_start_s=0.0, fade_out_s=1.0, max_rate_per_s=1e6), PERIOD * 1e-9)
    t = 200 * MS
    if state is State.CONFIGURED:
        return s, t
    assert s.arm(healthy(t))
    if state is State.ARMED:
        return s, t
    assert s.start(healthy(t))
    for _ in range(60):  # past the MCU-active grace (0.1 s) after the start
        t += PERIOD
        s.update(healthy(t, raw=0.8))
    if state is State.STOPPING:
        s.stop(t)
        t += PERIOD
        assert s.update(healthy(t, raw=0.8))[1] == 1
    assert s.state is state
    return s, t


#: fault inputs that fault in every state (the rest need a started device, see below)
ANY_STATE = {"estop", "mcu_fault", "nan", "policy", "range"}
ERROR_BURSTS = {
    "e2e": (dict(e2e_errors=SafetyConfig().e2e_error_budget + 1), "E2E errors"),
    "bus": (dict(bus_errors=SafetyConfig().bus_error_budget + 1), "bus errors"),
    "overrun": (dict(overrun=True), "overrun burst"),
}


@pytest.mark.parametrize("state", [State.CONFIGURED, State.ARMED, State.RUNNING, State.STOPPING])
@pytest.mark.parametrize("case", sorted(FAULT_CASES) + sorted(ERROR_BURSTS))
def test_every_state_by_every_fault(state, case):
    """The transition matrix: each fault kind from each non-fault state. Where it applies the very
    update that sees it returns the safe output and enters FAULT (latched); stale-sensor / heartbeat
    are not faults before arming (nothing armed yet), MCU ACTIVE is only required once running."""
    s, t = _in_state(state)
    kw, reason = FAULT_CASES[case] if case in FAULT_CASES else ERROR_BURSTS[case]
    t += PERIOD
    if case == "overrun":
        for _ in range(SafetyConfig().overrun_burst - 1):
            s.update(healthy(t, raw=0.8, **kw))
            t += PERIOD
    out = s.update(healthy(t, raw=0.8, **kw))
    applies = (
        case in ANY_STATE or case in ERROR_BURSTS
        or (case in ("stale", "heartbeat", "mcu_reset") and state is not State.CONFIGURED)
        or (case == "mcu_vented" and state in (State.RUNNING, State.STOPPING))
    )
    if applies:
        assert out == (0.0, 0) and s.state is State.FAULT and reason in s.reason
        assert s.transitions[-1].from_state is state
        t += PERIOD
        assert s.update(healthy(t, raw=0.8)) == (0.0, 0) and s.state is State.FAULT  # latched
        assert s.reset(t) and s.state is State.CONFIGURED
    else:
        assert s.state is state
