"""Stage 2 evaluation helpers: torque timing and stance/swing pHRI peaks from a recorded rollout."""

import types

import numpy as np
import pytest

from hil_sim.reference import ReferenceGait
from training.evaluate import torque_timing


def _record(torque_of_phase, phri_of_phase):
    ph = (np.arange(2000) % 500) / 500.0
    t = np.arange(2000) * 0.005
    tau = np.array([torque_of_phase(p) for p in ph])
    return {"t": t, "phase": ph, "torque": tau, "phri_x": np.array([phri_of_phase(p) for p in ph]),
            "phri_y": np.zeros_like(ph)}


def test_torque_timing_finds_a_push_off_window_and_splits_phri():
    env = types.SimpleNamespace(ref=ReferenceGait())
    rec = _record(lambda p: -40.0 if 0.40 <= p < 0.56 else 0.0, lambda p: -0.3 if 0.40 <= p < 0.56 else
                  (-0.1 if 0.80 <= p < 0.90 else 0.0))
    out = torque_timing(env, rec)
    toe_off = out["reference_toe_off_phase"]
    assert 0.55 <= toe_off <= 0.7                       # right toe-off of the measured gait
    assert out["active_phases"][0] == pytest.approx(0.40) and out["active_phases"][-1] == pytest.approx(0.54)
    assert out["torque_share_swing"] == 0.0 and out["peak_torque_phase"] == pytest.approx(0.40)
    assert out["_peak_phri_stance_bw"] == pytest.approx(0.3) and out["_peak_phri_swing_bw"] == pytest.approx(0.1)
    assert out["active_fraction_swing"] == 0.0 and 0.0 < out["active_fraction_stance"] < 0.5


def test_torque_timing_swing_torque_share():
    env = types.SimpleNamespace(ref=ReferenceGait())
    out = torque_timing(env, _record(lambda p: -10.0 if p >= 0.8 else 0.0, lambda p: 0.0))
    assert out["torque_share_swing"] == pytest.approx(1.0) and out["active_fraction_stance"] == 0.0
