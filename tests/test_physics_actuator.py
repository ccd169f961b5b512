"""Pneumatic actuator: pure delay, contraction lag, Hill activation, vent to the safe state."""

import math

import pytest

from hil_sim.actuator import PneumaticActuator, PneumaticParams

DT = 0.0025


def run(act, u, n):
    out = []
    for _ in range(n):
        act.command(u)
        out.append(act.step())
    return out


def test_pure_delay_then_monotone_rise_to_max_force():
    p = PneumaticParams(max_force=900.0, delay_s=0.08)
    act = PneumaticActuator(p, DT)
    a = run(act, 1.0, 400)
    n_delay = round(0.08 / DT)
    assert all(x == 0.0 for x in a[:n_delay])
    assert a[n_delay] > 0.0
    assert all(b >= x for x, b in zip(a, a[1:]))
    assert act.force == pytest.approx(900.0, rel=1e-3)


def test_contraction_dominates_the_rise_time():
    p = PneumaticParams(delay_s=0.0, contraction_time_constant_s=0.05, activation_time_constant_s=0.001)
    act = PneumaticActuator(p, DT)
    a = run(act, 1.0, round(0.05 / DT))
    assert a[-1] == pytest.approx(1 - math.exp(-1), abs=0.03)


def test_deactivation_is_slower_than_activation():
    p = PneumaticParams(delay_s=0.0, contraction_time_constant_s=0.001)
    up = PneumaticActuator(p, DT)
    rise = run(up, 1.0, 8)[-1]
    down = PneumaticActuator(p, DT)
    run(down, 1.0, 400)
    fall = 1.0 - run(down, 0.0, 8)[-1]
    assert rise > fall


def test_vent_empties_everything_at_once_even_what_is_in_the_delay_line():
    act = PneumaticActuator(PneumaticParams(), DT)
    run(act, 1.0, 200)
    act.command(1.0)
    act.vent()
    assert act.force == 0.0
    assert all(x == 0.0 for x in run(act, 0.0, 100))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -3.0])
def test_bad_commands_never_pressurise(bad):
    act = PneumaticActuator(PneumaticParams(delay_s=0.0), DT)
    assert max(run(act, bad, 50)) == 0.0


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="max_force"):
        PneumaticParams(max_force=0.0)
    with pytest.raises(ValueError, match="delay_s"):
        PneumaticParams(delay_s=-0.1)
