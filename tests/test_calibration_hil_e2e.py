"""End to end with the HIL simulator: its sensors carry known errors; calibrate from its device logs,
load the file into the device's observation pipeline, and compare observations with the simulator's truth.

The reference profiles are the simulation's own mean gait cycle (truth of the unassisted pass), i.e. the
"simulation profiles" the observations must match; calibration sees only the device logs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("hil_sim.demo")

pytestmark = pytest.mark.slow

HIL = {
    "hil_version": 1, "seed": 3,
    "mcu": {"rate_hz": 1000.0, "send_fsr_left": True},
    "plant": {"kind": "playback",
              "actuator": {"delay_s": 0.08, "time_constant_s": 0.05, "max_force_n": 600.0, "moment_arm_m": 0.10}},
    "sensors": {"encoder": {"offset_rad": 0.05, "noise_counts": 0.5},
                "loadcell": {"zero_code": 0, "noise_n": 0.3},
                "fsr_heel": {"f_half_n": 480.0, "zero_code": 30, "noise_codes": 2.0},
                "fsr_fore": {"f_half_n": 480.0, "zero_code": 20, "noise_codes": 2.0},
                "fsr_left": True},
    "bus": {"kind": "virtual", "channel": "afo-hil-calib-e2e"},
    "demo": {"unassisted_baseline": False},
}


def _replay(log: Path, calibration):
    """Device observations from the logged CAN frames, through device.observation with `calibration`."""
    from device.config import SensorConfig
    from device.logging import read_log
    from device.observation import ObservationBuilder, SampleAssembler
    from device.protocol import FrameError, load_contract

    db = load_contract()
    sensors = SensorConfig(mcu_rate_hz=1000.0)
    asm = SampleAssembler(sensors.required_frames, ("FSR_LEFT",))
    ob = ObservationBuilder(sensors, calibration)
    ts, vals = [], []
    for _topic, _t, m in read_log(log, topics={"/can/rx"}):
        if not m.get("ok") or m["id"] < 0:
            continue
        try:
            d = db.decode(m["id"], bytes.fromhex(m["data"]))
        except FrameError:
            continue
        if d.name in ("ENCODER", "LOADCELL", "FT_CUFF", "FSR_RIGHT", "FSR_LEFT"):
            s = asm.add(d.name, d.sample_id, d.signals, m["t_mono"])
            if s is not None:
                ts.append(s.t_ns * 1e-9)
                vals.append(list(ob.update(s)))
    return np.array(ts), np.array(vals)


def _rmse(a):
    return float(np.sqrt(np.mean(np.square(a))))


def test_hil_calibration_end_to_end(tmp_path):
    from calibration.pipeline import CalibrationOptions, calibrate_logs
    from calibration.reference import profiles_from_cycles, save_reference_file
    from device.calibration import Calibration, load_calibration, save_calibration
    from hil_sim.demo import hil_config_from_dict, run_pass

    hil = hil_config_from_dict(HIL)
    runs = {}
    for name, assist in (("unassisted", False), ("assisted", True)):
        runs[name] = run_pass(name, duration_s=20.0, hil=hil, severity_pct=87.5, policy_path=None, faults=[],
                              mode="lockstep", plant_kind="playback", assist=assist,
                              log_path=tmp_path / f"{name}.mcap", seed=3)
    truth = runs["unassisted"].trace
    bw_true = float(truth["body_weight"][0])
    strikes = truth["t"][1:][np.diff(truth["phase"]) < -0.5]
    ref = profiles_from_cycles(truth["t"], strikes[:-1], strikes[1:],
                               {"ankle_angle_r": truth["ankle"], "grf_r_vertical": truth["grf_r_v"] / bw_true},
                               bw_true, "HIL unassisted truth")
    save_reference_file(ref, tmp_path / "sim_profiles.json")

    result = calibrate_logs([tmp_path / "unassisted.mcap", tmp_path / "assisted.mcap"],
                            CalibrationOptions(reference_path=tmp_path / "sim_profiles.json"))
    cal_path = save_calibration(result.calibration, tmp_path / "calibration.yaml")
    cal = load_calibration(cal_path)                     # what the device loads

    ang, grf = cal.channel("ankle_angle_r"), cal.channel("grf_r_vertical")
    g_expected = 480.0 / 600.0 * cal.body_weight_n / bw_true
    print(f"\nangle scale {ang.scale:.4f} offset {ang.offset:+.4f} (true 1, -0.05); grf scale {grf.scale:.4f} "
          f"(true {g_expected:.4f}); FSR zero {cal.fsr.zero_heel_code}/{cal.fsr.zero_fore_code} (true 30/20); "
          f"delay {cal.actuator.delay_s * 1e3:.1f} ms tau {cal.actuator.time_constant_s * 1e3:.1f} ms (true 80/50)")
    assert ang.scale == pytest.approx(1.0, rel=0.02)
    assert abs(ang.offset + 0.05) < 0.02 * np.ptp(ref.profile("ankle_angle_r"))
    assert grf.scale == pytest.approx(g_expected, rel=0.02)
    assert abs(cal.fsr.zero_heel_code - 30) <= 1 and abs(cal.fsr.zero_fore_code - 20) <= 1
    assert abs(cal.actuator.delay_s - 0.08) < 0.005

    for name in ("unassisted", "assisted"):
        tr = runs[name].trace
        t_raw, v_raw = _replay(tmp_path / f"{name}.mcap", Calibration())
        t_cal, v_cal = _replay(tmp_path / f"{name}.mcap", cal)
        assert np.array_equal(t_raw, t_cal)
        # the device clock and the simulation clock differ by a constant: find it on the raw angle
        rel = t_raw - t_raw[0]
        lags = np.arange(-0.1, 1.5, 0.001)
        corr = [np.corrcoef(np.interp(rel + lag, tr["t"], tr["ankle"]), v_raw[:, 0])[0, 1] for lag in lags]
        lag = lags[int(np.argmax(corr))]
        ankle = np.interp(rel + lag, tr["t"], tr["ankle"])
        grf_bw = np.interp(rel + lag, tr["t"], tr["grf_r_v"] / tr["body_weight"])
        e = {k: (_rmse(v_raw[:, i] - x), _rmse(v_cal[:, i] - x)) for k, i, x in
             (("ankle_angle_r", 0, ankle), ("grf_r_vertical", 4, grf_bw))}
        print(f"{name}: ankle RMSE {e['ankle_angle_r'][0]:.4f} -> {e['ankle_angle_r'][1]:.4f} rad; "
              f"GRF RMSE {e['grf_r_vertical'][0]:.4f} -> {e['grf_r_vertical'][1]:.4f} BW (uncalibrated -> calibrated)")
        assert e["ankle_angle_r"][1] < 0.5 * e["ankle_angle_r"][0]
        assert e["grf_r_vertical"][1] < 0.2 * e["grf_r_vertical"][0]
