"""End to end with the HIL simulator (slow): its sensors carry known errors; the device records uncalibrated
logs; `afo-calibrate` (the CLI) fits a calibration file from them; the device loads that file (its config's
``calibration.path``) and the demo is run again. The device's logged observations are compared with the
simulator's ground truth, uncalibrated (the recording passes) against calibrated (the repeat passes).

The reference profiles are the simulation's own mean gait cycle (truth of the unassisted pass), i.e. the
"simulation profiles" the observations must match; calibration sees only the device logs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("hil_sim.demo")

from calibration.hil_trials import (  # noqa: E402
    HilInjection,
    fault_windows,
    left_grf_truth,
    record_trial,
    run_hil_pass,
)
from hil_sim.pacing import SimClock  # noqa: E402

pytestmark = pytest.mark.slow

INJ = HilInjection(seed=3, angle_scale=1.12, encoder_offset_rad=0.05, fsr_f_half_n=480.0, fsr_zero_heel=30,
                   fsr_zero_fore=20, delay_s=0.08, tau_s=0.05, missed_steps=(5,))
DURATION_S = 15.0
CHANNELS = ("ankle_angle_r", "orthosis_angle", "ankle_velocity_r", "orthosis_velocity", "grf_r_vertical",
            "grf_l_vertical")
UNITS = {"ankle_angle_r": "rad", "orthosis_angle": "rad", "ankle_velocity_r": "rad/s", "orthosis_velocity": "rad/s",
         "grf_r_vertical": "BW", "grf_l_vertical": "BW"}
SIM_CLOCK_START_NS = SimClock().start_ns   # lockstep: device time (ns) = this + sim time


def _observations(log: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The device's /observation topic: sim time (s) and values per observation name."""
    from hil_sim.demo import read_observations

    return read_observations(log, SIM_CLOCK_START_NS)


def _truth(trace: dict[str, np.ndarray], table, strap_compliance: float) -> dict[str, np.ndarray]:
    """Ground truth in observation units. The orthosis angle is the ankle plus the strap's give under the
    assist torque (the playback plant's law); the device has no ankle sensor, so its ankle_angle_r is
    the orthosis angle and differs from the true ankle by that give under assistance. Velocity truths are
    the true angles through the device's own velocity filter (device.observation.LowPassDifferentiator at
    the configured cutoff): the filter's lag is no sensor error, calibration cannot (and need not) remove it."""
    from device.config import SensorConfig
    from device.observation import LowPassDifferentiator

    bw = trace["body_weight"]
    t = trace["t"]
    ankle = trace["ankle"]
    orthosis = ankle + strap_compliance * trace["assist_torque"]
    dts = np.diff(t, prepend=t[0])

    def filtered_derivative(x):
        diff = LowPassDifferentiator(SensorConfig().velocity_cutoff_hz)
        diff.reset(float(x[0]))
        return np.array([diff.update(float(a), float(dt)) for a, dt in zip(x, dts)])

    return {"ankle_angle_r": ankle, "orthosis_angle": orthosis, "ankle_velocity_r": filtered_derivative(ankle),
            "orthosis_velocity": filtered_derivative(orthosis), "grf_r_vertical": trace["grf_r_v"] / bw,
            "grf_l_vertical": left_grf_truth(trace, table) / bw}


def _errors(log: Path, trace: dict[str, np.ndarray], table, faults: list[tuple[float, float]],
            strap_compliance: float) -> dict[str, float]:
    """RMS error of each observation against the truth at the observation's time, walking (t > 1 s) and
    outside the injected missed steps (a frozen insole is a sensor fault, not a calibration error), after
    the best common latency (-20..20 ms) on the angle."""
    t, obs = _observations(log)
    truth = _truth(trace, table, strap_compliance)
    keep = (t > 1.0) & (t < trace["t"][-1] - 0.05)
    for t0, t1 in faults:
        keep &= ~((t >= t0 - 0.05) & (t <= t1 + 0.3))
    t = t[keep]
    lags = np.arange(-0.02, 0.0205, 0.0005)
    a = obs["orthosis_angle"][keep]
    corr = [np.corrcoef(np.interp(t - lag, trace["t"], truth["orthosis_angle"]), a)[0, 1] for lag in lags]
    lag = float(lags[int(np.argmax(corr))])
    out = {}
    for name in CHANNELS:
        ref = np.interp(t - lag, trace["t"], truth[name])
        out[name] = float(np.sqrt(np.nanmean((obs[name][keep] - ref) ** 2)))
    out["lag_ms"] = lag * 1e3
    return out


def test_hil_calibration_end_to_end(tmp_path, capsys):
    from calibration.cli import main
    from device.calibration import load_calibration
    from hil_sim.demo import hil_config_from_dict
    from hil_sim.plant import load_gait_table

    trial = record_trial(INJ, tmp_path / "record", unassisted_s=DURATION_S, assisted_s=DURATION_S)
    cal_path = tmp_path / "calibration.yaml"
    rc = main([*map(str, trial.logs), "-o", str(cal_path), "--report", str(tmp_path / "report"),
               "--reference", str(trial.reference_path)])
    cli_out = capsys.readouterr().out
    assert rc == 0, cli_out
    cal = load_calibration(cal_path)                      # the device's loader
    ang, grf = cal.channel("ankle_angle_r"), cal.channel("grf_r_vertical")
    g_true = INJ.grf_scale(cal.body_weight_n, trial.body_weight_true_n)
    report = {p.name for p in (tmp_path / "report").iterdir()}
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())

    playback = hil_config_from_dict(INJ.hil_config()).playback
    table = load_gait_table(playback)
    give = playback.strap_compliance_rad_per_nm
    rows = {}
    for name, assist in (("unassisted", False), ("assisted", True)):
        rerun = run_hil_pass(INJ, tmp_path / "calibrated", name, assist, DURATION_S, calibration_path=cal_path)
        rows[name] = (_errors(trial.logs[0 if name == "unassisted" else 1], trial.traces[name], table,
                              trial.fault_windows[name], give),
                      _errors(tmp_path / "calibrated" / f"{name}.mcap", rerun.trace, table, fault_windows(rerun), give))
    with capsys.disabled():
        print(f"\n{cli_out.rstrip()}")
        print(f"truth: angle scale {INJ.true_angle_scale:.4f} offset {INJ.true_angle_offset:+.4f}; GRF scale "
              f"{g_true:.4f}; FSR zero {INJ.fsr_zero_heel}/{INJ.fsr_zero_fore}; delay {INJ.delay_s * 1e3:.0f} ms, "
              f"tau {INJ.tau_s * 1e3:.0f} ms")
        print("device /observation vs simulator truth, RMS error: uncalibrated -> calibrated (device loads the file)")
        for name, (raw, calib) in rows.items():
            print(f"  {name} pass (latency {raw['lag_ms']:.1f}/{calib['lag_ms']:.1f} ms):")
            for k in CHANNELS:
                print(f"    {k:18s} {raw[k]:8.4f} -> {calib[k]:8.4f} {UNITS[k]:5s} ({calib[k] / raw[k] * 100:5.1f} %)")

    assert ang.scale == pytest.approx(INJ.true_angle_scale, rel=0.02)
    assert abs(ang.offset - INJ.true_angle_offset) < 0.02 * np.ptp(trial.reference.profile("ankle_angle_r"))
    assert grf.scale == pytest.approx(g_true, rel=0.02)
    assert abs(cal.fsr.zero_heel_code - INJ.fsr_zero_heel) <= 1 and abs(cal.fsr.zero_fore_code - INJ.fsr_zero_fore) <= 1
    assert abs(cal.actuator.delay_s - INJ.delay_s) < 0.005
    assert {"profiles.png", "actuator_fit.png", "summary.json"} <= report
    assert {f"profile_{c}.png" for c in cal.channels} <= report       # before/after plot per calibrated channel
    assert summary["calibration"]["source_logs"] == cal.to_dict()["source_logs"]
    for name, (raw, calib) in rows.items():
        for k in CHANNELS:                               # every calibrated observation gets closer to the truth
            assert calib[k] < raw[k], (name, k)
        assert calib["orthosis_angle"] < 0.3 * raw["orthosis_angle"], name
        assert calib["grf_r_vertical"] < 0.3 * raw["grf_r_vertical"], name
        assert calib["orthosis_velocity"] < 0.5 * raw["orthosis_velocity"], name
    assert rows["unassisted"][1]["ankle_angle_r"] < 0.3 * rows["unassisted"][0]["ankle_angle_r"]
