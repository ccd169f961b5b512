"""Each fitting piece of calibration/ on synthetic signals with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.actuator_fit import ActuatorSegment, fit_actuator, xcorr_delay
from calibration.errors import CalibrationError
from calibration.gait_events import GaitEventConfig, contact_state, detect_gait_cycles, normalise_cycles
from calibration.profile_fit import fit_scale_offset, phase_alignment, shift_profile
from calibration.reference import SHIPPED_PROFILES, load_reference_file, profiles_from_cycles
from calibration.signals import first_order_lowpass, fsr_code, fsr_force, zero_order_hold
from calibration.standing import find_quiet_standing, swing_zero_code

DT = 0.001


def _gait_force(rng, n_cycles=30, period=1.1, stance=0.62, noise=5.0, standing_s=0.0):
    """Vertical foot force (N): half-sine stance bumps with jittered cycle durations; true heel strikes."""
    durs = period * (1 + 0.03 * rng.standard_normal(n_cycles))
    hs = standing_s + np.concatenate(([0.0], np.cumsum(durs)))[:-1] + 0.5
    t = np.arange(0.0, hs[-1] + durs[-1] + 0.5, DT)
    f = np.zeros_like(t)
    for s, d in zip(hs, durs):
        sel = (t >= s) & (t < s + stance * d)
        f[sel] = 800.0 * np.sin(np.pi * (t[sel] - s) / (stance * d)) ** 0.7
    if standing_s:
        f[t < standing_s] = 350.0
    return t, f + noise * rng.standard_normal(t.size), hs, durs


def test_first_order_lowpass_matches_recursion():
    x = np.random.default_rng(0).normal(size=5003)
    for a in (0.3, 0.95, 0.999):
        ref = np.empty_like(x)
        s = 0.2
        for k, v in enumerate(x):
            s = a * s + (1 - a) * v
            ref[k] = s
        np.testing.assert_allclose(first_order_lowpass(x, a, y0=0.2), ref, atol=1e-12)
    with pytest.raises(ValueError):
        first_order_lowpass(x, 1.0)


def test_fsr_law_round_trip_and_zero():
    f = np.array([0.0, 10.0, 300.0, 900.0])
    np.testing.assert_allclose(fsr_force(fsr_code(f, 37.0), 37.0), f, atol=1e-9)
    assert fsr_force(np.array([10.0]), zero_code=20)[0] == 0.0     # below the zero code: no force
    assert np.isfinite(fsr_force(np.array([5000.0]))).all()          # clipped to 4094, finite


def test_zero_order_hold():
    out = zero_order_hold(np.array([1.0, 2.0]), np.array([5.0, 7.0]), np.array([0.5, 1.0, 1.5, 2.0, 9.0]))
    np.testing.assert_array_equal(out, [0.0, 5.0, 5.0, 7.0, 7.0])


def test_contact_state_hysteresis():
    f = np.array([0, 5, 12, 8, 5, 12, 25, 15, 9, 4, 0], dtype=float)
    np.testing.assert_array_equal(contact_state(f, high=20, low=6).astype(int), [0, 0, 0, 0, 0, 0, 1, 1, 1, 0, 0])


def test_heel_strikes_found_under_noise_and_bounces():
    rng = np.random.default_rng(1)
    t, f, hs, durs = _gait_force(rng, noise=15.0)
    # contact bounce: a 30 ms dip to zero in mid stance of cycle 4 must not split the step
    i = np.searchsorted(t, hs[4] + 0.2)
    f[i:i + 30] = 0.0
    # a 40 ms spike in swing must not count as a step
    j = np.searchsorted(t, hs[9] + 0.9)
    f[j:j + 40] = 700.0
    c = detect_gait_cycles(t, f)
    assert c.heel_strikes.size == hs.size          # no split step, no extra step
    np.testing.assert_allclose(c.heel_strikes, hs, atol=0.01)
    assert c.rejected == 0


def test_missed_step_and_stumble_cycles_are_rejected():
    rng = np.random.default_rng(2)
    t, f, hs, durs = _gait_force(rng, noise=5.0)
    miss = (t >= hs[10] - 0.01) & (t < hs[11] - 0.1)     # the insole misses a whole stance phase
    f[miss] = 0.0
    c = detect_gait_cycles(t, f)
    assert c.rejected >= 1
    assert np.all(np.abs(c.durations - np.median(durs)) < 0.2 * np.median(durs))
    assert not np.any((c.start < hs[10]) & (c.end > hs[11]))   # the doubled cycle is not used
    assert np.all((c.stance_fraction > 0.55) & (c.stance_fraction < 0.7))


def test_cycles_with_logging_gaps_are_rejected():
    rng = np.random.default_rng(3)
    t, f, hs, _ = _gait_force(rng)
    cut = (t > hs[5] + 0.3) & (t < hs[5] + 0.5)
    c = detect_gait_cycles(t[~cut], f[~cut])
    assert not np.any((c.start <= hs[5] + 0.3) & (c.end >= hs[5] + 0.5))


def test_gait_event_errors():
    t = np.arange(0.0, 20.0, DT)
    with pytest.raises(CalibrationError, match="no gait cycles found"):
        detect_gait_cycles(t, np.full(t.size, 300.0))
    with pytest.raises(CalibrationError, match="no gait cycles found"):
        detect_gait_cycles(t, np.where(t > 10.0, 500.0, 0.0))
    rng = np.random.default_rng(4)
    t, f, _, _ = _gait_force(rng, n_cycles=4)
    with pytest.raises(CalibrationError, match="too few steps"):
        detect_gait_cycles(t, f, GaitEventConfig(min_cycles=5))


def test_normalise_cycles_maps_0_to_100_percent():
    t = np.arange(0.0, 10.0, DT)
    x = np.sin(2 * np.pi * t / 1.25)
    start = np.array([0.0, 1.25, 2.5])
    prof = normalise_cycles(t, x, start, start + 1.25, 101)
    assert prof.shape == (3, 101)
    np.testing.assert_allclose(prof, np.tile(np.sin(2 * np.pi * np.linspace(0, 1, 101)), (3, 1)), atol=1e-5)


def test_scale_offset_fit_recovers_known_map():
    ref = load_reference_file(SHIPPED_PROFILES)
    r = ref.profile("ankle_angle_r")
    measured = (r - 0.04) / 1.3 + 0.001 * np.random.default_rng(5).standard_normal(r.size)
    fit = fit_scale_offset(measured, r, "ankle_angle_r")
    assert fit.scale == pytest.approx(1.3, rel=0.01)
    assert fit.offset == pytest.approx(0.04, abs=0.003)
    assert fit.r2 > 0.99 and fit.residual < 0.003
    with pytest.raises(ValueError, match="flat"):
        fit_scale_offset(np.zeros(101), r)


def test_phase_alignment_recovers_shift():
    ref = load_reference_file(SHIPPED_PROFILES)
    g = ref.profile("grf_r_vertical")
    shifted = shift_profile(g, ref.percent, -1.5) * 0.8 + 0.02
    s = phase_alignment(shifted, g, ref.percent)
    assert s == pytest.approx(1.5, abs=0.1)
    np.testing.assert_allclose(shift_profile(shift_profile(g, ref.percent, 2.0), ref.percent, -2.0), g, atol=0.02)


def _actuator_signals(rng, delay_s, tau_s, seconds=40.0, noise=2.0):
    n = int(seconds / DT)
    t = np.arange(n) * DT
    phase = (t % 1.1) / 1.1
    level = rng.uniform(0.5, 1.0, int(seconds / 1.1) + 2)[(t // 1.1).astype(int)]
    u = np.where((phase > 0.3) & (phase < 0.52), level, 0.0)
    u = np.repeat(u[::10], 10)[:n]                       # 100 Hz control, zero-order hold
    d = int(round(delay_s / DT))
    y = first_order_lowpass(np.concatenate((np.zeros(d), u[: n - d])), np.exp(-DT / tau_s))
    f = 300.0 * y + 5.0 + noise * rng.standard_normal(n)
    bounds = np.array([[int(k * 1100), int((k + 1) * 1100)] for k in range(int(seconds / 1.1) - 1)])
    return u, f, bounds


@pytest.mark.parametrize("delay_s, tau_s", [(0.04, 0.02), (0.09, 0.06), (0.15, 0.03)])
def test_actuator_delay_and_lag_recovered(delay_s, tau_s):
    rng = np.random.default_rng(int(delay_s * 1000))
    u, f, bounds = _actuator_signals(rng, delay_s, tau_s)
    fit = fit_actuator([ActuatorSegment(u, f, DT, 0.0, bounds)], n_bootstrap=100)
    assert fit.delay_s == pytest.approx(delay_s, abs=0.002)
    assert fit.time_constant_s == pytest.approx(tau_s, rel=0.1)
    assert fit.gain_n == pytest.approx(300.0, rel=0.03)
    assert 0.0 < fit.delay_uncertainty_s < 0.005
    assert fit.r2 > 0.95
    # cross-correlation alone sees delay + lag, so it lands later than the pure delay
    assert xcorr_delay(u, f, DT, 0.3) > delay_s


def test_actuator_uncertainty_grows_with_noise():
    rng = np.random.default_rng(9)
    u, f, b = _actuator_signals(rng, 0.08, 0.05, noise=2.0)
    u2, f2, b2 = _actuator_signals(np.random.default_rng(9), 0.08, 0.05, noise=60.0)
    lo = fit_actuator([ActuatorSegment(u, f, DT, 0.0, b)], n_bootstrap=100)
    hi = fit_actuator([ActuatorSegment(u2, f2, DT, 0.0, b2)], n_bootstrap=100)
    assert hi.delay_uncertainty_s > lo.delay_uncertainty_s
    assert abs(hi.delay_s - 0.08) < 0.005


def test_actuator_constant_command_refused():
    n = 5000
    with pytest.raises(ValueError, match="never changes"):
        fit_actuator([ActuatorSegment(np.zeros(n), np.ones(n), DT)])


def test_quiet_standing_body_weight_and_swing_zero():
    rng = np.random.default_rng(6)
    t, f, hs, durs = _gait_force(rng, standing_s=5.0)
    angle = np.where(t < 5.0, 0.01, 0.2 * np.sin(2 * np.pi * t / 1.1)) + 0.0005 * rng.standard_normal(t.size)
    est = find_quiet_standing(t, angle, f, None)
    assert est is not None and not est.both_feet
    assert est.body_weight_n == pytest.approx(700.0, rel=0.01)      # twice the right foot's 350 N
    assert est.duration_s >= 4.0
    walking_only = t > 5.5
    assert find_quiet_standing(t[walking_only], angle[walking_only], f[walking_only], None) is None
    code = np.where(f > 50, 2000.0, 33.0) + rng.normal(0, 2, t.size)
    c = detect_gait_cycles(t, f)
    assert swing_zero_code(t, code, c.toe_off[:-1], c.start[1:]) == 33


def test_profiles_from_cycles():
    t = np.arange(0.0, 12.0, DT)
    start = np.arange(0.5, 10.0, 1.2)
    sig = {"ankle_angle_r": np.sin(2 * np.pi * (t - 0.5) / 1.2), "grf_r_vertical": np.cos(2 * np.pi * (t - 0.5) / 1.2)}
    ref = profiles_from_cycles(t, start[:-1], start[1:], sig, 700.0, "test")
    assert ref.profile("ankle_angle_r")[25] == pytest.approx(1.0, abs=1e-3)
    # velocity filled as the derivative: 2*pi/1.2 rad/s peak
    assert ref.profile("ankle_velocity_r")[0] == pytest.approx(2 * np.pi / 1.2, rel=0.01)
