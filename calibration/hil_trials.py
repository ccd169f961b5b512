"""Calibration trials recorded on the HIL simulator, with known injected sensor and actuator errors.

The simulator's "true" sensors differ from the nominal models the device assumes (INTERFACES.md
section 6) by parameters chosen here, so the calibration the device needs is known exactly:

- encoder: ``counts_per_rev = round(16384 / angle_scale)`` and a mounting offset; the device decodes with
  16384 counts/rev, so ``ankle_angle = (16384 / counts_per_rev) * si - offset_rad``;
- FSR: a true half-scale force ``f_half`` and zero codes; with the nominal inverse law the measured force
  is exactly ``600 / f_half`` times the true one, so the GRF scale is ``f_half / 600 * bw_used / bw_true``;
- actuator: pure delay and first-order time constant of the simulated pneumatic muscle;
- missed steps: the right insole freezes at its heel-strike reading for a whole stance phase
  (``stuck_sensor`` faults triggered on heel strikes), so the step is lost in the log;
- noise on every sensor.

Each trial is an unassisted pass and an assisted pass (the device's MCAP logs, recorded uncalibrated as
in the field) plus the simulator's truth. The reference profiles are the simulation's own mean gait
cycle of the unassisted pass (what the observations must match); the calibration sees only the logs.

Imports ``hil_sim`` inside its functions (tests and the example only; ``afo-calibrate`` itself needs no
simulator). ``run_hil_pass`` loads a calibration into the device through ``hil_sim.demo.run_pass``'s
``calibration_path`` (the option behind ``afo-hil demo --calibration FILE``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.reference import ReferenceProfiles, profiles_from_cycles, save_reference_file
from calibration.signals import FSR_F_HALF_N

ENCODER_COUNTS = 16384


@dataclass(frozen=True)
class HilInjection:
    """The simulator's true sensor and actuator parameters for one trial (SI units, ADC codes)."""

    seed: int = 0
    angle_scale: float = 1.0           # calibration scale the encoder needs (counts_per_rev = 16384 / scale)
    encoder_offset_rad: float = 0.0    # mounting offset: the calibration offset is minus this
    encoder_noise_counts: float = 0.5
    fsr_f_half_n: float = 600.0
    fsr_zero_heel: int = 0
    fsr_zero_fore: int = 0
    fsr_noise_codes: float = 2.0
    loadcell_noise_n: float = 0.3
    delay_s: float = 0.08
    tau_s: float = 0.05
    missed_steps: tuple[int, ...] = (4,)   # right heel strikes (counted from 1) whose stance is lost
    stuck_s: float = 0.8                   # how long the insole stays frozen (covers one stance phase)
    severity_pct: float = 87.5
    left_insole: bool = False              # the device reads FSR_LEFT (sensors.left_grf: fsr) instead of mirroring

    @property
    def counts_per_rev(self) -> int:
        return int(round(ENCODER_COUNTS / self.angle_scale))

    @property
    def true_angle_scale(self) -> float:
        """The exact scale after rounding counts_per_rev to an integer."""
        return ENCODER_COUNTS / self.counts_per_rev

    @property
    def true_angle_offset(self) -> float:
        return -self.encoder_offset_rad

    def grf_scale(self, body_weight_used_n: float, body_weight_true_n: float) -> float:
        """Scale from nominal-law GRF / body_weight_used to true BW."""
        return self.fsr_f_half_n / FSR_F_HALF_N * body_weight_used_n / body_weight_true_n

    def hil_config(self, channel: str = "afo-calib-hil") -> dict:
        """The afo-hil YAML mapping (hil_sim/default_hil.yaml layout) with these true parameters."""
        fsr = {"f_half_n": self.fsr_f_half_n, "noise_codes": self.fsr_noise_codes}
        return {
            "hil_version": 1, "seed": self.seed,
            "mcu": {"rate_hz": 1000.0, "send_fsr_left": True},
            "plant": {"kind": "playback",
                      "actuator": {"delay_s": self.delay_s, "time_constant_s": self.tau_s,
                                   "max_force_n": 600.0, "moment_arm_m": 0.10}},
            "sensors": {"encoder": {"counts_per_rev": self.counts_per_rev, "offset_rad": self.encoder_offset_rad,
                                    "noise_counts": self.encoder_noise_counts},
                        "loadcell": {"zero_code": 0, "noise_n": self.loadcell_noise_n},
                        "fsr_heel": {**fsr, "zero_code": self.fsr_zero_heel},
                        "fsr_fore": {**fsr, "zero_code": self.fsr_zero_fore},
                        "fsr_left": True},
            "bus": {"kind": "virtual", "channel": channel},
            "demo": {"unassisted_baseline": False},
        }

    def fault_script(self) -> dict:
        """Fault-script mapping (hil_sim.faults) that loses the right insole over the missed steps."""
        return {"faults": [
            {"kind": "stuck_sensor", "at": {"heel_strike": int(n)}, "duration_s": self.stuck_s,
             "frame": "FSR_RIGHT", "signal": sig, "name": f"missed step {n} ({sig})"}
            for n in self.missed_steps for sig in ("HeelCode", "ForeCode")
        ]}


@dataclass
class HilTrial:
    """Logs, truth and reference of one HIL calibration trial."""

    injection: HilInjection
    logs: list[Path]
    traces: dict[str, dict[str, np.ndarray]]        # pass name -> demo trace (sim truth, per MCU sample)
    reference: ReferenceProfiles
    reference_path: Path
    body_weight_true_n: float
    wall_s: dict[str, float] = field(default_factory=dict)
    fault_windows: dict[str, list[tuple[float, float]]] = field(default_factory=dict)   # sim s, per pass


def fault_windows(pass_result) -> list[tuple[float, float]]:
    """(injected, cleared) sim times (s) of the faults a pass injected (missed steps)."""
    out = []
    for f in pass_result.faults:
        t1 = f.get("cleared_t")
        out.append((float(f["injected_t"]), float("inf") if t1 is None else float(t1)))
    return out


def left_grf_truth(trace: dict[str, np.ndarray], table) -> np.ndarray:
    """Left vertical GRF (N) of the playback plant at the trace's gait phases (the plant plays the table)."""
    grid = np.linspace(0.0, 1.0, table.grf_l.shape[0])
    return np.interp(np.mod(trace["phase"], 1.0), grid, table.grf_l[:, 1])


def heel_strike_times(trace: dict[str, np.ndarray]) -> np.ndarray:
    """Right heel strikes (s) of the simulation: where the gait phase wraps."""
    return trace["t"][1:][np.diff(trace["phase"]) < -0.5]


def reference_from_trace(trace: dict[str, np.ndarray], table, source: str) -> ReferenceProfiles:
    """The simulation's mean gait cycle (observation units) from a pass's truth."""
    bw = float(trace["body_weight"][0])
    strikes = heel_strike_times(trace)
    if strikes.size < 3:
        raise ValueError(f"the pass has only {strikes.size} heel strikes; run it longer")
    return profiles_from_cycles(
        trace["t"], strikes[:-1], strikes[1:],
        {"ankle_angle_r": trace["ankle"], "grf_r_vertical": trace["grf_r_v"] / bw,
         "grf_l_vertical": left_grf_truth(trace, table) / bw},
        bw, source)


def run_hil_pass(inj: HilInjection, out_dir: Path, name: str, assist: bool, duration_s: float,
                 calibration_path: Path | None = None, faults: bool = True, channel: str | None = None):
    """One lockstep demo pass (playback plant, the device's rule policy) logging to OUT/NAME.mcap.

    ``calibration_path`` loads that file into the device (the device config's ``calibration.path``);
    ``inj.left_insole`` makes the device read the left insole (``sensors.left_grf: fsr``).
    Returns hil_sim.demo.PassResult.
    """
    from hil_sim import demo
    from hil_sim.faults import parse_faults

    Path(out_dir).mkdir(parents=True, exist_ok=True)
    hil = demo.hil_config_from_dict(inj.hil_config(channel or f"afo-calib-hil-{inj.seed}"))
    specs = parse_faults(inj.fault_script()) if faults and inj.missed_steps else []

    def left_insole(cfg):
        if not inj.left_insole:
            return cfg
        frames = tuple(cfg.sensors.required_frames) + ("FSR_LEFT",)
        return dataclasses.replace(cfg, sensors=dataclasses.replace(cfg.sensors, left_grf="fsr",
                                                                   required_frames=frames))

    return demo.run_pass(name, duration_s=duration_s, hil=hil, severity_pct=inj.severity_pct, policy_path=None,
                         faults=specs, mode="lockstep", plant_kind="playback", assist=assist,
                         log_path=Path(out_dir) / f"{name}.mcap", seed=inj.seed,
                         calibration_path=calibration_path, configure=left_insole)


def record_trial(inj: HilInjection, out_dir: str | Path, unassisted_s: float = 12.0,
                 assisted_s: float = 12.0) -> HilTrial:
    """Run the unassisted and the assisted pass and build the simulation reference (see module doc)."""
    from hil_sim.demo import hil_config_from_dict
    from hil_sim.plant import load_gait_table

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = load_gait_table(hil_config_from_dict(inj.hil_config()).playback)
    traces, logs, wall, windows = {}, [], {}, {}
    for name, assist, dur in (("unassisted", False, unassisted_s), ("assisted", True, assisted_s)):
        r = run_hil_pass(inj, out, name, assist, dur)
        traces[name] = r.trace
        logs.append(out / f"{name}.mcap")
        wall[name] = r.wall_s
        windows[name] = fault_windows(r)
    ref = reference_from_trace(traces["unassisted"], table, f"HIL seed {inj.seed} unassisted truth")
    ref_path = save_reference_file(ref, out / "sim_profiles.json")
    return HilTrial(inj, logs, traces, ref, ref_path, float(traces["unassisted"]["body_weight"][0]), wall, windows)


#: The example of docs/img/calibration_*.png (the same true parameters as calibration/example_hil.yaml).
EXAMPLE = HilInjection(seed=7, angle_scale=1.12, encoder_offset_rad=0.05, fsr_f_half_n=480.0, fsr_zero_heel=30,
                       fsr_zero_fore=20, delay_s=0.08, tau_s=0.05, missed_steps=(5,))


def main(argv: list[str] | None = None) -> int:
    """``python -m calibration.hil_trials --out DIR [--docs docs/img]``: record the example HIL trial
    (unassisted + assisted demo passes with the EXAMPLE errors), run ``afo-calibrate`` on its logs against
    the simulation's profiles, print fitted vs true values; ``--docs`` also writes the README figures."""
    import argparse

    from calibration.cli import main as calibrate_main

    ap = argparse.ArgumentParser(prog="python -m calibration.hil_trials", description=main.__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/calib_example"))
    ap.add_argument("--duration", type=float, default=15.0, help="sim seconds per pass")
    ap.add_argument("--docs", type=Path, default=None, help="folder for calibration_profiles.png / _actuator.png")
    args = ap.parse_args(argv)
    inj = EXAMPLE
    trial = record_trial(inj, args.out, unassisted_s=args.duration, assisted_s=args.duration)
    cal_path = args.out / "calibration.yaml"
    rc = calibrate_main([*map(str, trial.logs), "-o", str(cal_path), "--report", str(args.out / "report"),
                         "--reference", str(trial.reference_path), "-q"])
    if rc != 0:
        return rc
    from device.calibration import load_calibration

    cal = load_calibration(cal_path)
    g_true = inj.grf_scale(cal.body_weight_n, trial.body_weight_true_n)
    a, g = cal.channel("ankle_angle_r"), cal.channel("grf_r_vertical")
    print(f"angle scale {a.scale:.4f} (true {inj.true_angle_scale:.4f}), offset {a.offset:+.4f} "
          f"(true {inj.true_angle_offset:+.4f}); GRF scale {g.scale:.4f} (true {g_true:.4f}); FSR zero "
          f"{cal.fsr.zero_heel_code}/{cal.fsr.zero_fore_code} (true {inj.fsr_zero_heel}/{inj.fsr_zero_fore}); "
          f"delay {cal.actuator.delay_s * 1e3:.1f} ms (true {inj.delay_s * 1e3:.0f}), time constant "
          f"{cal.actuator.time_constant_s * 1e3:.1f} ms (true {inj.tau_s * 1e3:.0f})")
    print(f"wrote {cal_path} and {args.out / 'report'}")
    if args.docs is not None:
        import shutil
        import tempfile

        from calibration.pipeline import CalibrationOptions, calibrate_logs
        from calibration.report import write_report

        result = calibrate_logs(trial.logs, CalibrationOptions(reference_path=trial.reference_path))
        args.docs.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp:
            write_report(result, tmp, dpi=90)
            for src, dst in (("profiles.png", "calibration_profiles.png"), ("actuator_fit.png", "calibration_actuator.png")):
                shutil.copyfile(Path(tmp) / src, args.docs / dst)
                print(f"wrote {args.docs / dst}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
