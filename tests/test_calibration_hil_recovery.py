"""Recovery of known injected sensor/actuator errors from logs made by the HIL simulator (slow).

Several seeds, each with its own true encoder scale and offset, FSR law and zero codes, actuator delay
and time constant, sensor noise and missed steps (the right insole frozen over whole stance phases).
The device logs are recorded uncalibrated, as in the field; `afo-calibrate` sees only them (plus the
simulation's reference profiles). Goal (issue 8): scale within 2 %, offset within 2 % of the channel's
range, delay within 5 ms. Prints one table row per seed.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

pytest.importorskip("hil_sim.demo")

from calibration.hil_trials import HilInjection, record_trial  # noqa: E402
from calibration.pipeline import CalibrationOptions, calibrate_logs  # noqa: E402

pytestmark = pytest.mark.slow

INJECTIONS = [
    HilInjection(seed=0, angle_scale=1.15, encoder_offset_rad=0.03, fsr_f_half_n=520.0, fsr_zero_heel=30,
                 fsr_zero_fore=20, delay_s=0.08, tau_s=0.05, missed_steps=(4,)),
    HilInjection(seed=1, angle_scale=0.90, encoder_offset_rad=-0.05, fsr_f_half_n=650.0, fsr_zero_heel=12,
                 fsr_zero_fore=40, delay_s=0.06, tau_s=0.03, missed_steps=(3, 8), left_insole=True),
    HilInjection(seed=2, angle_scale=1.05, encoder_offset_rad=0.0, fsr_f_half_n=480.0, fsr_zero_heel=0,
                 fsr_zero_fore=0, delay_s=0.12, tau_s=0.07, missed_steps=(5,), encoder_noise_counts=1.5,
                 fsr_noise_codes=5.0, loadcell_noise_n=2.0),
    HilInjection(seed=3, angle_scale=1.22, encoder_offset_rad=0.06, fsr_f_half_n=560.0, fsr_zero_heel=45,
                 fsr_zero_fore=25, delay_s=0.10, tau_s=0.04, missed_steps=(2, 7)),
]
DURATION_S = 15.0


def test_recovers_injected_errors_from_hil_logs(tmp_path):
    rows, failures = [], []
    for inj in INJECTIONS:
        trial = record_trial(inj, tmp_path / f"seed{inj.seed}", unassisted_s=DURATION_S, assisted_s=DURATION_S)
        result = calibrate_logs(trial.logs, CalibrationOptions(reference_path=trial.reference_path))
        cal = result.calibration
        ref = trial.reference
        ang, grf = cal.channel("ankle_angle_r"), cal.channel("grf_r_vertical")
        g_true = inj.grf_scale(cal.body_weight_n, trial.body_weight_true_n)
        a_range = float(np.ptp(ref.profile("ankle_angle_r")))
        g_range = float(np.ptp(ref.profile("grf_r_vertical")))
        row = {
            "seed": inj.seed,
            "a_scale": (ang.scale, inj.true_angle_scale, abs(ang.scale / inj.true_angle_scale - 1.0)),
            "a_offset": (ang.offset, inj.true_angle_offset, abs(ang.offset - inj.true_angle_offset) / a_range),
            "g_scale": (grf.scale, g_true, abs(grf.scale / g_true - 1.0)),
            "g_offset": (grf.offset, 0.0, abs(grf.offset) / g_range),
            "delay": (cal.actuator.delay_s, inj.delay_s, abs(cal.actuator.delay_s - inj.delay_s)),
            "tau": (cal.actuator.time_constant_s, inj.tau_s, abs(cal.actuator.time_constant_s / inj.tau_s - 1.0)),
            "zero": ((cal.fsr.zero_heel_code, cal.fsr.zero_fore_code), (inj.fsr_zero_heel, inj.fsr_zero_fore)),
            "cycles": (result.n_cycles, sum(tr.cycles.rejected for tr in result.trials)),
            "unc": cal.actuator.delay_uncertainty_s,
            "left": None,
        }
        if inj.left_insole:          # the device read FSR_LEFT: the left foot has its own fitted map
            gl = cal.channel("grf_l_vertical")
            row["left"] = (gl.scale, g_true, abs(gl.scale / g_true - 1.0), abs(gl.offset) / g_range,
                           result.fits["grf_l_vertical"].fitted)
        rows.append(row)
        checks = {
            "angle scale within 2 %": row["a_scale"][2] < 0.02,
            "angle offset within 2 % of range": row["a_offset"][2] < 0.02,
            "GRF scale within 2 %": row["g_scale"][2] < 0.02,
            "GRF offset within 2 % of range": row["g_offset"][2] < 0.02,
            "delay within 5 ms": row["delay"][2] < 0.005,
            "time constant within 15 %": row["tau"][2] < 0.15,
            "FSR zero codes within 2 codes": max(abs(a - b) for a, b in zip(*row["zero"])) <= 2,
            "missed steps rejected": row["cycles"][1] >= len(inj.missed_steps),
            "delay uncertainty given, < 5 ms": row["unc"] is not None and row["unc"] < 0.005,
            "left GRF fitted, scale within 2 %, offset within 2 % of range": row["left"] is None
            or (row["left"][4] and row["left"][2] < 0.02 and row["left"][3] < 0.02),
            "source logs' sha256": [s.sha256 for s in cal.source_logs]
            == [hashlib.sha256(p.read_bytes()).hexdigest() for p in trial.logs],
        }
        failures += [f"seed {inj.seed}: {k}" for k, ok in checks.items() if not ok]

    head = (f"{'seed':>4} | {'angle scale fit/true (err)':>28} | {'angle offset fit/true (%rng)':>30} | "
            f"{'GRF scale fit/true (err)':>26} | {'GRF off (%rng)':>14} | {'delay ms fit/true':>17} | "
            f"{'tau ms fit/true':>15} | {'FSR zero fit/true':>19} | cycles ok/rej | left GRF scale fit (err)")
    lines = ["", f"HIL recovery (unassisted + assisted pass per seed, {DURATION_S:.0f} s each)", head,
             "-" * len(head)]
    for r in rows:
        a, o, g, go, d, t = r["a_scale"], r["a_offset"], r["g_scale"], r["g_offset"], r["delay"], r["tau"]
        lines.append(
            f"{r['seed']:>4} | {a[0]:8.4f}/{a[1]:.4f} ({a[2] * 100:5.2f} %) | "
            f"{o[0]:+8.4f}/{o[1]:+.4f} ({o[2] * 100:5.2f} %) | "
            f"{g[0]:7.4f}/{g[1]:.4f} ({g[2] * 100:5.2f} %) | {go[2] * 100:11.2f} % | "
            f"{d[0] * 1e3:6.1f}/{d[1] * 1e3:5.1f} +-{r['unc'] * 1e3:3.1f} | {t[0] * 1e3:6.1f}/{t[1] * 1e3:5.1f} | "
            f"{str(r['zero'][0]):>9}/{str(r['zero'][1]):<9} | {r['cycles'][0]:>6}/{r['cycles'][1]:<6} | "
            + ("mirrored (no left insole)" if r["left"] is None else f"{r['left'][0]:.4f} ({r['left'][2] * 100:.2f} %)"))
    worst = {k: max(r[k][2] for r in rows) for k in ("a_scale", "a_offset", "g_scale", "g_offset", "delay")}
    lines.append(f"worst: angle scale {worst['a_scale'] * 100:.2f} %, angle offset {worst['a_offset'] * 100:.2f} % "
                 f"of range, GRF scale {worst['g_scale'] * 100:.2f} %, GRF offset {worst['g_offset'] * 100:.2f} % "
                 f"of range, delay {worst['delay'] * 1e3:.2f} ms (goals 2 %, 2 %, 2 %, 2 %, 5 ms)")
    table = "\n".join(lines)
    print(table)
    assert not failures, "\n".join(failures) + table
