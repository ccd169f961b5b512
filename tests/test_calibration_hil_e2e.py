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

from calibration.hil_trials import HilInjection, left_grf_truth, record_trial, run_hil_pass  # noqa: E402

pytestmark = pytest.mark.slow

INJ = HilInjection(seed=3, angle_scale=1.12, encoder_offset_rad=0.05, fsr_f_half_n=480.0, fsr_zero_heel=30,
                   fsr_zero_fore=20, delay_s=0.08, tau_s=0.05, missed_steps=(5,))
DURATION_S = 15.0
CHANNELS = ("ankle_angle_r", "ankle_velocity_r", "grf_r_vertical", "grf_l_vertical")
SIM_CLOCK_START_NS = 1_000_000_000   # hil_sim.pacing.SimClock: lockstep device time = this + sim time


def _observations(log: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The device's /observation topic: sim time (s) and values per observation name."""
    from device.logging import read_log

    ts, rows, names = [], [], None
    for _topic, _t, m in read_log(log, topics={"/observation"}):
        names = names or m["names"]
        ts.append((m["t_mono"] - SIM_CLOCK_START_NS) * 1e-9)
        rows.append([np.nan if v is None else v for v in m["values"]])
    vals = np.asarray(rows, dtype=float)
    return np.asarray(ts), {n: vals[:, i] for i, n in enumerate(names)}


def _truth(trace: dict[str, np.ndarray], table) -> dict[str, np.ndarray]:
    bw = trace["body_weight"]
    return {"ankle_angle_r": trace["ankle"],
            "ankle_velocity_r": np.gradient(trace["ankle"], trace["t"]),
            "grf_r_vertical": trace["grf_r_v"] / bw,
            "grf_l_vertical": left_grf_truth(trace, table) / bw}


def _errors(log: Path, trace: dict[str, np.ndarray], table) -> dict[str, float]:
    """RMS error of each observation against the truth at the observation's time, walking only (t > 1 s),
    after the best common latency (0..20 ms: acquisition + transport + control period) on the angle."""
    t, obs = _observations(log)
    truth = _truth(trace, table)
    keep = (t > 1.0) & (t < trace["t"][-1] - 0.05)
    t = t[keep]
    lags = np.arange(0.0, 0.0205, 0.0005)
    a = obs["ankle_angle_r"][keep]
    corr = [np.corrcoef(np.interp(t - lag, trace["t"], truth["ankle_angle_r"]), a)[0, 1] for lag in lags]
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

    table = load_gait_table(hil_config_from_dict(INJ.hil_config()).playback)
    rows = {}
    for name, assist in (("unassisted", False), ("assisted", True)):
        rerun = run_hil_pass(INJ, tmp_path / "calibrated", name, assist, DURATION_S, calibration_path=cal_path)
        rows[name] = (_errors(trial.logs[0 if name == "unassisted" else 1], trial.traces[name], table),
                      _errors(tmp_path / "calibrated" / f"{name}.mcap", rerun.trace, table))
    with capsys.disabled():
        print(f"\n{cli_out.rstrip()}")
        print(f"truth: angle scale {INJ.true_angle_scale:.4f} offset {INJ.true_angle_offset:+.4f}; GRF scale "
              f"{g_true:.4f}; FSR zero {INJ.fsr_zero_heel}/{INJ.fsr_zero_fore}; delay {INJ.delay_s * 1e3:.0f} ms, "
              f"tau {INJ.tau_s * 1e3:.0f} ms")
        print("device /observation vs simulator truth, RMS error: uncalibrated -> calibrated (device loads the file)")
        for name, (raw, calib) in rows.items():
            print(f"  {name:10s} " + "; ".join(
                f"{k} {raw[k]:.4f} -> {calib[k]:.4f} ({calib[k] / raw[k] * 100:.0f} %)" for k in CHANNELS)
                + f"  [latency {raw['lag_ms']:.1f}/{calib['lag_ms']:.1f} ms]")

    assert ang.scale == pytest.approx(INJ.true_angle_scale, rel=0.02)
    assert abs(ang.offset - INJ.true_angle_offset) < 0.02 * np.ptp(trial.reference.profile("ankle_angle_r"))
    assert grf.scale == pytest.approx(g_true, rel=0.02)
    assert abs(cal.fsr.zero_heel_code - INJ.fsr_zero_heel) <= 1 and abs(cal.fsr.zero_fore_code - INJ.fsr_zero_fore) <= 1
    assert abs(cal.actuator.delay_s - INJ.delay_s) < 0.005
    assert {"profiles.png", "actuator_fit.png", "summary.json"} <= report
    assert {f"profile_{c}.png" for c in cal.channels} <= report       # before/after plot per calibrated channel
    assert summary["calibration"]["source_logs"] == cal.to_dict()["source_logs"]
    for name, (raw, calib) in rows.items():
        assert calib["ankle_angle_r"] < 0.3 * raw["ankle_angle_r"], name
        assert calib["ankle_velocity_r"] < raw["ankle_velocity_r"], name
        assert calib["grf_r_vertical"] < 0.3 * raw["grf_r_vertical"], name
        assert calib["grf_l_vertical"] < raw["grf_l_vertical"], name
