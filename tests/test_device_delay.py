"""Delay compensation on a synthetic periodic gait: the predictive mode advances the command by tau
(lag measured by cross-correlation); the paper's scale_shift mode makes the action fire earlier."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_device_support import make_policy_onnx

from device.config import DelayConfig, PredictiveConfig, ScaleShiftConfig
from device.delay import (
    NoCompensation,
    PhasePredictor,
    PolynomialPredictor,
    ScaleShift,
    extrapolation_weights,
    make_compensator,
)
from device.policy import ExpectedContract, PolicyRunner

DT = 0.002
STRIDE = 1.1
TAU = 0.08


def gait(t: np.ndarray, stride: float = STRIDE) -> tuple[np.ndarray, np.ndarray]:
    """Orthosis angle (rad) and right vertical GRF (BW) of a smooth periodic gait."""
    ph = (t / stride) % 1.0
    angle = 0.15 * np.sin(2 * np.pi * ph) + 0.05 * np.sin(4 * np.pi * ph + 1.0)
    grf = np.where(ph < 0.6, 1.1 * np.sin(np.pi * np.minimum(ph, 0.6) / 0.6), 0.0)
    return angle, grf


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    path = make_policy_onnx(tmp_path_factory.mktemp("p") / "tiny.onnx")
    return PolicyRunner.load(path, ExpectedContract())


def commands(policy, comp, seconds: float = 12.0, noise: float = 0.0, seed: int = 0):
    t = np.arange(0.0, seconds, DT)
    angle, grf = gait(t)
    rng = np.random.default_rng(seed)
    ref, out = [], []
    for k in range(len(t)):
        obs = [angle[k], 0.0, angle[k] + rng.normal(0, noise), 0.0, grf[k] + rng.normal(0, 10 * noise),
               0.0, 0.0, 0.0]
        ref.append(float(policy.run(obs)[0]))
        out.append(float(policy.run(comp.apply(float(t[k]), list(obs)))[0]))
    return np.array(ref), np.array(out)


def lead_s(ref: np.ndarray, out: np.ndarray, skip_s: float = 4.0, max_lag_s: float = 0.25) -> float:
    """How far `out` leads `ref` (s): the lag maximising their cross-correlation."""
    k0 = int(skip_s / DT)
    a = out[k0:] - out[k0:].mean()
    b = ref[k0:] - ref[k0:].mean()
    m = int(max_lag_s / DT)
    lags = np.arange(-m, m + 1)
    xc = [np.dot(a[m:-m], np.roll(b, -lag)[m:-m]) for lag in lags]
    return float(lags[int(np.argmax(xc))] * DT)


def test_phase_predictor_advances_the_command_by_tau(policy):
    comp = make_compensator(DelayConfig(mode="predictive"), TAU, DT)
    assert isinstance(comp, PhasePredictor)
    ref, out = commands(policy, comp, noise=0.002)
    assert comp.used_template
    assert lead_s(ref, out) == pytest.approx(TAU, abs=0.006)
    assert lead_s(ref, commands(policy, NoCompensation())[1]) == 0.0  # the measure itself is unbiased
    # beyond a shift, the predicted command has the shape of the true one tau later
    k0, n = int(4.0 / DT), int(TAU / DT)
    assert np.mean(np.abs(out[k0:-n] - ref[k0 + n :])) < 0.05


def test_poly_predictor_advances_the_command_by_about_tau(policy):
    comp = make_compensator(DelayConfig(mode="predictive", predictive=PredictiveConfig(method="poly")), TAU, DT)
    assert isinstance(comp, PolynomialPredictor)
    ref, out = commands(policy, comp, seconds=8.0, noise=0.001)
    assert lead_s(ref, out, skip_s=1.0) == pytest.approx(TAU, abs=0.02)


def test_phase_predictor_falls_back_before_a_template_and_when_walking_stops():
    comp = PhasePredictor(PredictiveConfig(), TAU, DT, heel_strike_bw=0.2, default_stride_s=STRIDE)
    t = np.arange(0.0, 6.0, DT)
    angle, grf = gait(t)
    used = []
    for k in range(len(t)):
        comp.apply(float(t[k]), [angle[k], 0, angle[k], 0, grf[k], 0, 0, 0])
        used.append(comp.used_template)
    first_template = used.index(True) * DT
    assert STRIDE < first_template < 2 * STRIDE + 0.1  # after the first whole stride
    for k in range(1500):  # standing still, foot loaded: no heel strikes, phase runs out
        comp.apply(6.0 + k * DT, [0.05, 0, 0.05, 0, 0.5, 0, 0, 0])
    assert not comp.used_template


def test_config_tau_overrides_calibration():
    cfg = DelayConfig(mode="predictive", predictive=PredictiveConfig(tau_s=0.05))
    assert make_compensator(cfg, 0.08, DT).tau_s == 0.05
    assert make_compensator(DelayConfig(mode="predictive"), 0.08, DT).tau_s == 0.08
    assert isinstance(make_compensator(DelayConfig(mode="none"), 0.08, DT), NoCompensation)


def test_extrapolation_weights_are_exact_on_polynomials():
    w = extrapolation_weights(20, 2, DT, TAU)
    t = (np.arange(20) - 19) * DT
    x = 0.3 + 2.0 * t - 5.0 * t**2
    assert w @ x == pytest.approx(0.3 + 2.0 * TAU - 5.0 * TAU**2, rel=1e-9)
    assert w.sum() == pytest.approx(1.0)


def test_scale_shift_transform_and_it_fires_earlier(policy):
    cfg = ScaleShiftConfig(angle_scale=1.3, angle_shift_rad=0.01, grf_scale=1.2, grf_shift_bw=0.02)
    comp = make_compensator(DelayConfig(mode="scale_shift", scale_shift=cfg), TAU, DT)
    assert isinstance(comp, ScaleShift)
    obs = [0.1, 1.0, 0.2, 2.0, 0.5, 0.1, 0.4, 0.05]
    out = comp.apply(0.0, obs)
    assert out == pytest.approx([0.14, 1.0, 0.27, 2.0, 0.62, 0.1, 0.5, 0.05])
    assert obs == [0.1, 1.0, 0.2, 2.0, 0.5, 0.1, 0.4, 0.05]  # input untouched
    ref, shifted = commands(policy, comp, seconds=6.0)
    t = np.arange(0.0, 6.0, DT)
    # onset of high action in each stride: earlier with the scale factors
    def onsets(c):
        above = c > 0.5
        return t[1:][above[1:] & ~above[:-1]]
    r, s = onsets(ref), onsets(shifted)
    assert len(r) == len(s) >= 4
    assert np.all(r - s > 0.02)
    assert math.isclose(comp.tau_s, TAU)
