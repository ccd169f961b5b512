"""Known injected sensor scale/offset, FSR law, zero codes and actuator delay are recovered from MCAP logs.

Logs are synthetic device logs (calibration.synthetic) with noise, cycle-to-cycle variation and missed
steps, written with the mcap library and read back through the calibration's reader.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from calibration.pipeline import calibrate_logs
from calibration.reference import load_reference
from calibration.signals import FSR_F_HALF_N
from calibration.synthetic import SyntheticTrialConfig, expected_grf_scale, write_synthetic_log
from device.calibration import DEFAULT_BODY_WEIGHT_N, load_calibration, save_calibration

CASES = [
    # seed, angle scale, angle offset (rad), FSR F_half (N), delay (s), tau (s), standing (s), left insole
    (0, 1.15, -0.03, 520.0, 0.085, 0.045, 4.0, False),
    (1, 0.90, 0.05, 650.0, 0.060, 0.030, 0.0, False),
    (2, 1.05, 0.00, 600.0, 0.120, 0.070, 4.0, True),
    (3, 1.22, -0.06, 480.0, 0.100, 0.050, 0.0, True),
]


@pytest.fixture(scope="module")
def reference():
    return load_reference()


@pytest.mark.parametrize("seed, a_scale, a_offset, f_half, delay, tau, standing, left", CASES)
def test_recovers_injected_parameters(tmp_path, reference, seed, a_scale, a_offset, f_half, delay, tau, standing,
                                      left):
    cfg = SyntheticTrialConfig(duration_s=45.0, seed=seed, angle_scale=a_scale, angle_offset=a_offset,
                               fsr_f_half_n=f_half, delay_s=delay, tau_s=tau, standing_s=standing, left_fsr=left,
                               missed_steps=2, fsr_zero_heel=30 + seed, fsr_zero_fore=18 + seed)
    log = write_synthetic_log(tmp_path / "trial.mcap", cfg) and tmp_path / "trial.mcap"
    result = calibrate_logs([log])
    cal = result.calibration
    ang = cal.channel("ankle_angle_r")
    grf = cal.channel("grf_r_vertical")
    ang_range = float(np.ptp(reference.profile("ankle_angle_r")))
    grf_range = float(np.ptp(reference.profile("grf_r_vertical")))
    g_expected = expected_grf_scale(cfg, cal.body_weight_n)
    print(f"seed {seed}: angle scale {ang.scale:.4f} (true {a_scale}), offset {ang.offset:+.4f} (true {a_offset:+}); "
          f"grf scale {grf.scale:.4f} (true {g_expected:.4f}); delay {cal.actuator.delay_s * 1e3:.1f} ms "
          f"(true {delay * 1e3:.0f}); tau {cal.actuator.time_constant_s * 1e3:.1f} ms (true {tau * 1e3:.0f}); "
          f"BW {cal.body_weight_n:.1f} N; rejected cycles {[tr.cycles.rejected for tr in result.trials]}")
    assert ang.scale == pytest.approx(a_scale, rel=0.02)
    assert abs(ang.offset - a_offset) < 0.02 * ang_range
    assert grf.scale == pytest.approx(g_expected, rel=0.02)
    assert abs(grf.offset) < 0.02 * grf_range
    assert abs(cal.actuator.delay_s - delay) < 0.005
    assert cal.actuator.time_constant_s == pytest.approx(tau, rel=0.15)
    assert cal.actuator.delay_uncertainty_s is not None and cal.actuator.delay_uncertainty_s < 0.005
    assert abs(cal.fsr.zero_heel_code - cfg.fsr_zero_heel) <= 1
    assert abs(cal.fsr.zero_fore_code - cfg.fsr_zero_fore) <= 1
    # velocities share the angle scale, no offset; the mirrored/fitted left foot has its own entry
    assert cal.channel("ankle_velocity_r").scale == ang.scale and cal.channel("ankle_velocity_r").offset == 0.0
    assert result.fits["grf_l_vertical"].fitted is left
    if left:
        assert cal.channel("grf_l_vertical").scale == pytest.approx(g_expected, rel=0.03)
    # missed steps were detected and their doubled cycles rejected
    assert sum(tr.cycles.rejected for tr in result.trials) >= 1
    # body weight: quiet standing (in nominal-law newtons) when present, else the default
    if standing:
        assert result.standing is not None
        assert cal.body_weight_n == pytest.approx(cfg.body_weight_n * FSR_F_HALF_N / f_half, rel=0.01)
    else:
        assert result.standing is None and cal.body_weight_n == DEFAULT_BODY_WEIGHT_N
        assert any("quiet standing" in w for w in result.warnings)
    # provenance and the round trip through the device's schema
    assert cal.source_logs[0].sha256 == hashlib.sha256(log.read_bytes()).hexdigest()
    assert cal.calibration_version == 1
    assert load_calibration(save_calibration(cal, tmp_path / "cal.yaml")) == cal


def test_calibration_improves_observations_against_truth(tmp_path):
    """Apply the fitted file the way the device does (obs = scale * si + offset) and compare with truth."""
    cfg = SyntheticTrialConfig(duration_s=40.0, seed=7, angle_scale=1.2, angle_offset=0.04, fsr_f_half_n=500.0)
    truth = write_synthetic_log(tmp_path / "t.mcap", cfg)
    cal = calibrate_logs([tmp_path / "t.mcap"]).calibration
    walk = truth.walking
    raw = truth.encoder_si[walk]
    err_before = np.sqrt(np.mean((raw - truth.ankle_angle[walk]) ** 2))
    err_after = np.sqrt(np.mean((cal.apply("ankle_angle_r", raw) - truth.ankle_angle[walk]) ** 2))
    print(f"ankle angle RMSE vs truth: uncalibrated {err_before:.4f} rad, calibrated {err_after:.4f} rad")
    assert err_after < 0.25 * err_before


def test_noisy_load_cell_on_unassisted_trial_is_not_assistance(tmp_path):
    """A noisy load cell (3 N std) on a trial with assistance off: its cycles count as unassisted and its
    flat force is kept out of the actuator fit (it would drag the delay and time constant)."""
    free = SyntheticTrialConfig(duration_s=30.0, seed=21, assist=False, force_noise_n=3.0, standing_s=0.0,
                                delay_s=0.12, tau_s=0.07)
    helped = SyntheticTrialConfig(duration_s=30.0, seed=22, force_noise_n=3.0, standing_s=0.0, delay_s=0.12,
                                  tau_s=0.07)
    write_synthetic_log(tmp_path / "free.mcap", free)
    write_synthetic_log(tmp_path / "helped.mcap", helped)
    result = calibrate_logs([tmp_path / "free.mcap", tmp_path / "helped.mcap"])
    free_tr, helped_tr = result.trials
    print(f"assisted cycles: unassisted trial {int(free_tr.assisted.sum())}/{free_tr.cycles.n}, assisted trial "
          f"{int(helped_tr.assisted.sum())}/{helped_tr.cycles.n}; actuator segments {len(result.actuator_segments)}; "
          f"delay {result.calibration.actuator.delay_s * 1e3:.1f} ms, tau "
          f"{result.calibration.actuator.time_constant_s * 1e3:.1f} ms (true 120, 70)")
    assert not free_tr.assisted.any()
    assert helped_tr.assisted.mean() > 0.8
    assert len(result.actuator_segments) == 1
    assert not any("unassisted gait cycles" in w for w in result.warnings)
    assert abs(result.calibration.actuator.delay_s - 0.12) < 0.005
    assert result.calibration.actuator.time_constant_s == pytest.approx(0.07, rel=0.15)


def test_example_hil_config_matches_the_example_injection():
    """calibration/example_hil.yaml (for afo-hil demo) and calibration.hil_trials.EXAMPLE (README figures)
    describe the same true sensors and actuator."""
    from pathlib import Path

    import yaml

    from calibration.hil_trials import EXAMPLE

    doc = yaml.safe_load((Path(__file__).parents[1] / "calibration" / "example_hil.yaml").read_text())
    ref = EXAMPLE.hil_config()
    assert doc["sensors"]["encoder"]["counts_per_rev"] == ref["sensors"]["encoder"]["counts_per_rev"]
    assert doc["sensors"]["encoder"]["offset_rad"] == ref["sensors"]["encoder"]["offset_rad"]
    for k in ("fsr_heel", "fsr_fore"):
        assert doc["sensors"][k]["f_half_n"] == ref["sensors"][k]["f_half_n"]
        assert doc["sensors"][k]["zero_code"] == ref["sensors"][k]["zero_code"]
    assert doc["plant"]["actuator"] == ref["plant"]["actuator"]


def test_far_from_unity_angle_scale_is_flagged(tmp_path):
    """An encoder's scale is fixed by its resolution: a fitted angle scale far from 1 is reported as a
    probable reference/gait mismatch (the fit is still written); a plausible one is not."""
    for scale, flagged in ((1.4, True), (1.05, False)):
        write_synthetic_log(tmp_path / f"s{scale}.mcap", SyntheticTrialConfig(duration_s=25.0, seed=5, angle_scale=scale))
        res = calibrate_logs([tmp_path / f"s{scale}.mcap"])
        assert res.calibration.channel("ankle_angle_r").scale == pytest.approx(scale, rel=0.02)
        assert any("is far from 1" in w for w in res.warnings) is flagged, (scale, res.warnings)
