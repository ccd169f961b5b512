"""Calibration from logged gait trials: logs -> gait cycles -> fits -> device calibration file.

Observation-space convention (INTERFACES.md sections 4 and 6): the device computes an uncalibrated
value ``si`` per observation (orthosis angle in rad from the encoder; vertical GRF in BW from the FSR
inverse law with the file's FSR zero codes and ``body_weight_n``) and applies ``scale * si + offset``.
This module computes those same ``si`` from ``/sensors`` and fits scale and offset so that the mean
gait-cycle profile of each channel matches the reference profile.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.actuator_fit import ActuatorFit, ActuatorSegment, fit_actuator
from calibration.errors import CalibrationError
from calibration.gait_events import GaitCycles, GaitEventConfig, detect_gait_cycles, normalise_cycles
from calibration.log_reader import TrialLog, read_trial
from calibration.profile_fit import ChannelFit, evaluate_map, fit_scale_offset, phase_alignment, shift_profile
from calibration.reference import N_POINTS, ReferenceProfiles, load_reference
from calibration.signals import FSR_F_HALF_N, fsr_force, uniform_grid, zero_order_hold
from calibration.standing import StandingConfig, StandingEstimate, find_quiet_standing, swing_zero_code
from device.calibration import (
    DEFAULT_BODY_WEIGHT_N,
    ActuatorCalibration,
    Calibration,
    ChannelCalibration,
    FsrCalibration,
    SourceLog,
)

GENERATOR = "afo-calibrate 1"


@dataclass(frozen=True)
class CalibrationOptions:
    """Fit settings. ``body_weight_n`` overrides the quiet-standing estimate (N)."""

    body_weight_n: float | None = None
    reference_path: Path | None = None
    gait: GaitEventConfig = field(default_factory=GaitEventConfig)
    standing: StandingConfig = field(default_factory=StandingConfig)
    max_delay_s: float = 0.3
    n_bootstrap: int = 200
    allow_truncated: bool = False
    fsr_f_half_n: float = FSR_F_HALF_N   # the device config's FSR half-scale force, N
    seed: int = 0


@dataclass(frozen=True)
class TrialSignals:
    """One log's calibration inputs on its sensor time base (s)."""

    log: TrialLog
    t: np.ndarray
    angle: np.ndarray           # encoder angle, rad
    force_r: np.ndarray         # right foot vertical force, nominal FSR law, N
    force_l: np.ndarray | None  # left foot, N (None without the left insole)
    cycles: GaitCycles
    zero_heel: int
    zero_fore: int
    assisted: np.ndarray        # per accepted cycle: the actuator was commanded during (or just before) it


@dataclass(frozen=True)
class CalibrationResult:
    """The calibration and everything the report shows."""

    calibration: Calibration
    fits: dict[str, ChannelFit]
    measured: dict[str, np.ndarray]      # mean si profile per channel (101 points)
    measured_std: dict[str, np.ndarray]
    reference: ReferenceProfiles
    actuator: ActuatorFit | None
    actuator_segments: list[ActuatorSegment]
    standing: StandingEstimate | None
    trials: list[TrialSignals]
    warnings: list[str]
    phase_shift_pct: float = 0.0          # cycle-start alignment applied to the measured profiles
    profile_cycles: int = 0               # cycles the profile fits used

    @property
    def n_cycles(self) -> int:
        return sum(tr.cycles.n for tr in self.trials)


def _drop_invalid_samples(log: TrialLog) -> TrialLog:
    """Samples whose encoder or right-FSR value is missing (null / NaN in /sensors) are removed: they
    become logging gaps, and the cycles they fall in are rejected. Raises when most samples are invalid."""
    s = log.sensors
    ok = np.isfinite(s["angle"]) & np.isfinite(s["heel_r"]) & np.isfinite(s["fore_r"])
    if ok.all():
        return log
    bad = {c: int((~np.isfinite(s[c])).sum()) for c in ("angle", "heel_r", "fore_r")}
    if ok.mean() < 0.5:
        raise CalibrationError(
            f"{log.path}: {100.0 * (1.0 - ok.mean()):.0f} % of the /sensors samples have no valid encoder or "
            f"right FSR value (null/NaN counts {bad}); check the sensor cables and re-record the trial"
        )
    return dataclasses.replace(log, sensor_t=log.sensor_t[ok], sensors={k: v[ok] for k, v in s.items()})


def _prepare_trial(log: TrialLog, opts: CalibrationOptions) -> TrialSignals:
    src = str(log.path)
    if log.sensor_t.size < 100:
        raise CalibrationError(f"{src}: only {log.sensor_t.size} sensor samples; record a longer trial")
    log = _drop_invalid_samples(log)
    s = log.sensors
    t = log.sensor_t
    heel, fore = s["heel_r"], s["fore_r"]
    # events are scale-free: detect on the raw code sum, then zero the insole from the swing phases
    cycles = detect_gait_cycles(t, heel + fore, opts.gait, source=src)
    nxt = np.searchsorted(cycles.heel_strikes, cycles.toe_off)
    ok = nxt < cycles.heel_strikes.size
    strike_after = cycles.heel_strikes[np.clip(nxt, 0, cycles.heel_strikes.size - 1)]
    zh = swing_zero_code(t, heel, cycles.toe_off[ok], strike_after[ok])
    zf = swing_zero_code(t, fore, cycles.toe_off[ok], strike_after[ok])
    force_r = fsr_force(heel, zh, opts.fsr_f_half_n) + fsr_force(fore, zf, opts.fsr_f_half_n)
    force_l = None
    if log.has_left_fsr:
        force_l = fsr_force(s["heel_l"], zh, opts.fsr_f_half_n) + fsr_force(s["fore_l"], zf, opts.fsr_f_half_n)
    return TrialSignals(log, t, s["angle"], force_r, force_l, cycles, zh, zf, _assisted_cycles(log, t, cycles))


def _smoothed_force(f: np.ndarray, window: int = 25) -> tuple[np.ndarray, float]:
    """Moving average of the load-cell force (N, NaN as 0) and the noise std left in it (N).

    The raw noise is estimated from first differences (robust: median absolute deviation), so a
    noisy load cell on an unassisted trial is not mistaken for an actuator response.
    """
    f = np.nan_to_num(np.asarray(f, dtype=float), nan=0.0)
    if f.size < 2:
        return f, 0.0
    d = np.diff(f)
    sigma = float(np.median(np.abs(d - np.median(d)))) / 0.6745 / np.sqrt(2.0)
    w = int(max(1, min(window, f.size)))
    c = np.concatenate(([0.0], np.cumsum(f)))
    out = np.empty_like(f)
    out[w - 1:] = (c[w:] - c[:-w]) / w
    out[: w - 1] = out[w - 1]
    return out, sigma / np.sqrt(w)


def _response_threshold(noise_n: float, force_response_n: float) -> float:
    """Force rise (N) that counts as an actuator response: the floor, or 8 noise stds of the smoothed force."""
    return max(force_response_n, 8.0 * noise_n)


def _assisted_cycles(log: TrialLog, t: np.ndarray, cycles: GaitCycles, threshold: float = 0.02,
                     lead_s: float = 0.3, force_response_n: float = 10.0) -> np.ndarray:
    """True for cycles in which the actuator assisted.

    With a load cell: the (smoothed) cable force rose more than ``force_response_n`` (or 8 noise stds)
    above the trial's baseline in the cycle (a command the valve did not act on is no assistance).
    Without one: a command above ``threshold`` in [start - lead_s, end) (the actuator delay).
    """
    if "force" in log.sensors:
        f, noise = _smoothed_force(log.sensors["force"])
        base = float(np.percentile(f, 1.0))
        i0 = np.searchsorted(t, cycles.start)
        i1 = np.searchsorted(t, cycles.end)
        peak = np.array([f[a:max(b, a + 1)].max() if a < f.size else base for a, b in zip(i0, i1)])
        return peak - base > _response_threshold(noise, force_response_n)
    if log.action_t.size == 0:
        return np.zeros(cycles.n, dtype=bool)
    cmd = np.nan_to_num(log.command, nan=0.0)
    # the command holding at the window start counts too (zero-order hold)
    i0 = np.clip(np.searchsorted(log.action_t, cycles.start - lead_s, side="right") - 1, 0, None)
    i1 = np.searchsorted(log.action_t, cycles.end, side="left")
    peak = np.array([cmd[a:max(b, a + 1)].max() for a, b in zip(i0, i1)])
    return peak > threshold


def _actuator_segments(tr: TrialSignals, min_len_s: float) -> list[ActuatorSegment]:
    """Command and load-cell force on uniform grids, one per gap-free stretch of the log."""
    log = tr.log
    if "force" not in log.sensors or log.action_t.size < 2:
        return []
    cmd = np.nan_to_num(log.command, nan=0.0)
    if np.ptp(cmd) < 0.02:
        return []
    t_all = tr.t
    f_all = log.sensors["force"]
    dt_nom = float(np.median(np.diff(t_all)))
    breaks = np.flatnonzero(np.diff(t_all) > 5.0 * dt_nom) + 1
    out = []
    for idx in np.split(np.arange(t_all.size), breaks):
        t = t_all[idx]
        t = t[t >= log.action_t[0]]
        if t.size < 2 or t[-1] - t[0] < min_len_s:
            continue
        sel = idx[-t.size:]
        grid, dt = uniform_grid(t)
        f = np.interp(grid, t, f_all[sel])
        u = zero_order_hold(log.action_t, cmd, grid + 1e-3 * dt)  # tolerate float jitter of equal stamps
        fs, noise = _smoothed_force(f)
        if np.ptp(u) < 0.02 or np.percentile(fs, 99.5) - np.percentile(fs, 0.5) < _response_threshold(noise, 10.0):
            continue  # no command change, or the actuator did not respond (vented / unassisted pass)
        i0 = np.searchsorted(grid, tr.cycles.start)
        i1 = np.searchsorted(grid, tr.cycles.end)
        keep = (i0 > 0) & (i1 < grid.size) & (tr.cycles.start >= grid[0]) & (tr.cycles.end <= grid[-1])
        out.append(ActuatorSegment(u, f, dt, float(grid[0]), np.column_stack([i0[keep], i1[keep]])))
    return out


def _profiles(trials: list[TrialSignals], name: str, bw: float, use_assisted: bool) -> np.ndarray | None:
    rows = []
    for tr in trials:
        sel = np.ones(tr.cycles.n, dtype=bool) if use_assisted else ~tr.assisted
        if not sel.any():
            continue
        if name == "angle":
            x = tr.angle
        elif name == "grf_r":
            x = tr.force_r / bw
        elif tr.force_l is not None:
            x = tr.force_l / bw
        else:
            continue
        rows.append(normalise_cycles(tr.t, x, tr.cycles.start[sel], tr.cycles.end[sel], N_POINTS))
    return np.vstack(rows) if rows else None


def calibrate_trials(logs: Sequence[TrialLog], opts: CalibrationOptions = CalibrationOptions()) -> CalibrationResult:
    """Fit a calibration from already-read logs (see module doc)."""
    if not logs:
        raise CalibrationError("no logs given; pass one or more .mcap gait-trial logs")
    ref = load_reference(opts.reference_path)
    warnings: list[str] = []
    trials = [_prepare_trial(log, opts) for log in logs]
    total = sum(tr.cycles.n for tr in trials)
    if total < opts.gait.min_cycles:
        raise CalibrationError(f"too few steps: {total} valid gait cycles in all logs, need {opts.gait.min_cycles}")

    # body weight: option, else quiet standing (duration-weighted over logs), else the default
    estimates = [e for tr in trials
                 if (e := find_quiet_standing(tr.t, tr.angle, tr.force_r, tr.force_l, opts.standing))]
    standing = None
    if estimates:
        w = np.array([e.duration_s for e in estimates])
        bw_stand = float(np.sum(w * [e.body_weight_n for e in estimates]) / w.sum())
        standing = StandingEstimate(bw_stand, float(w.sum()), tuple(s for e in estimates for s in e.segments),
                                    all(e.both_feet for e in estimates))
    if opts.body_weight_n is not None:
        bw = float(opts.body_weight_n)
    elif standing is not None:
        bw = standing.body_weight_n
    else:
        bw = DEFAULT_BODY_WEIGHT_N
        warnings.append(f"no quiet standing segment found: body weight left at {bw} N (pass --body-weight-n or "
                        "record 5 s of quiet standing); the GRF scale absorbs the difference")

    measured: dict[str, np.ndarray] = {}
    measured_std: dict[str, np.ndarray] = {}
    fits: dict[str, ChannelFit] = {}
    # assistance changes the gait: match profiles on unassisted cycles when there are enough
    n_free = int(sum((~tr.assisted).sum() for tr in trials))
    use_assisted = n_free < opts.gait.min_cycles
    if use_assisted:
        warnings.append(f"only {n_free} unassisted gait cycles: sensor profiles were matched on assisted walking "
                        "too, so the angle scale/offset also absorb how assistance changes the gait (record a trial "
                        "with assistance off, or pass --reference profiles of the assisted simulation)")
    ang = _profiles(trials, "angle", bw, use_assisted)
    grf_r = _profiles(trials, "grf_r", bw, use_assisted)
    grf_l = _profiles(trials, "grf_l", bw, use_assisted)
    mean_dur = float(np.mean(np.concatenate([tr.cycles.durations for tr in trials])))
    # align the cycle start with the reference's heel-strike definition, using the right GRF shape
    shift = phase_alignment(grf_r.mean(axis=0), ref.profile("grf_r_vertical"), ref.percent)
    for key, prof in (("ankle_angle_r", ang), ("grf_r_vertical", grf_r), ("grf_l_vertical", grf_l)):
        if prof is not None:
            measured[key] = shift_profile(prof.mean(axis=0), ref.percent, shift)
            measured_std[key] = shift_profile(prof.std(axis=0), ref.percent, shift)
    try:
        fits["ankle_angle_r"] = fit_scale_offset(measured["ankle_angle_r"], ref.profile("ankle_angle_r"),
                                                 "ankle_angle_r")
        fits["grf_r_vertical"] = fit_scale_offset(measured["grf_r_vertical"], ref.profile("grf_r_vertical"),
                                                  "grf_r_vertical")
    except ValueError as exc:
        raise CalibrationError(f"cannot fit: {exc}; check the sensor wiring and record walking trials") from None
    a = fits["ankle_angle_r"]
    measured["orthosis_angle"] = measured["ankle_angle_r"]
    measured_std["orthosis_angle"] = measured_std["ankle_angle_r"]
    fits["orthosis_angle"] = evaluate_map(measured["orthosis_angle"], ref.profile("orthosis_angle"), a.scale,
                                          a.offset, "orthosis_angle", "same encoder as ankle_angle_r")
    # velocities: derivative of the angle, so the same scale and no offset
    vel = np.gradient(measured["ankle_angle_r"], ref.percent) * 100.0 / mean_dur
    for key in ("ankle_velocity_r", "orthosis_velocity"):
        measured[key] = vel
        measured_std[key] = np.zeros_like(vel)
        fits[key] = evaluate_map(vel, ref.profile(key), a.scale, 0.0, key, "derivative of the calibrated angle")
    if "grf_l_vertical" in measured:
        fits["grf_l_vertical"] = fit_scale_offset(measured["grf_l_vertical"], ref.profile("grf_l_vertical"),
                                                  "grf_l_vertical")
    else:
        g = fits["grf_r_vertical"]
        note = "no left insole: mirrored from the right foot, same map"
        if "grf_l_vertical" in ref.profiles:
            # the device mirrors the right foot half a cycle earlier: quality of that against the reference
            mirrored = shift_profile(measured["grf_r_vertical"], ref.percent, 50.0)
            fits["grf_l_vertical"] = evaluate_map(mirrored, ref.profile("grf_l_vertical"), g.scale, g.offset,
                                                  "grf_l_vertical", note)
        else:
            fits["grf_l_vertical"] = ChannelFit("grf_l_vertical", g.scale, g.offset, g.r2, g.residual, False, note)
    if abs(a.scale - 1.0) > 0.25:
        warnings.append(f"ankle_angle_r: scale {a.scale:.3f} is far from 1; an absolute encoder's scale is set by its "
                        "resolution, so this more likely means the walking differs from the reference (assisted or "
                        "impaired gait vs the reference profiles) than a sensor error: check --reference and record "
                        "a trial with assistance off")
    for key in ("ankle_angle_r", "grf_r_vertical", "grf_l_vertical"):
        f = fits[key]
        if f.fitted and f.r2 < 0.8:
            warnings.append(f"{key}: poor profile match (r2 = {f.r2:.2f}); check the sensor or the reference")

    segments = [s for tr in trials for s in _actuator_segments(tr, 2.0 * opts.max_delay_s + 1.0)]
    actuator_fit = None
    if segments:
        dt0 = segments[0].dt
        segments = [s for s in segments if abs(s.dt - dt0) < 1e-6 * dt0]
        try:
            actuator_fit = fit_actuator(segments, max_delay_s=opts.max_delay_s, n_bootstrap=opts.n_bootstrap,
                                        seed=opts.seed)
        except ValueError as exc:
            warnings.append(f"actuator not fitted: {exc}")
    else:
        warnings.append("actuator not fitted: no log has a changing /action command with load-cell force "
                        "(record a trial with assistance on)")

    channels = {
        name: ChannelCalibration(f.scale, f.offset, float(np.clip(f.r2, -1e6, 1.0)), f.residual)
        for name, f in fits.items()
    }
    zh = int(np.median([tr.zero_heel for tr in trials]))
    zf = int(np.median([tr.zero_fore for tr in trials]))
    act = ActuatorCalibration()
    if actuator_fit is not None:
        unc = actuator_fit.delay_uncertainty_s
        act = ActuatorCalibration(actuator_fit.delay_s, actuator_fit.time_constant_s,
                                  None if not np.isfinite(unc) else unc)
    cal = Calibration(
        body_weight_n=bw, channels=channels, fsr=FsrCalibration(zh, zf), actuator=act,
        source_logs=tuple(SourceLog(str(tr.log.path), tr.log.sha256) for tr in trials),
        created_utc=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"), generator=GENERATOR,
    )
    return CalibrationResult(cal, fits, measured, measured_std, ref, actuator_fit, segments, standing, trials,
                             warnings, shift, int(ang.shape[0]))


def calibrate_logs(paths: Sequence[str | Path], opts: CalibrationOptions = CalibrationOptions(),
                   progress: bool = False) -> CalibrationResult:
    """Read the logs and fit (see calibrate_trials)."""
    it = list(paths)
    if progress:
        try:
            from tqdm import tqdm

            it = tqdm(it, desc="reading logs", unit="log")
        except ImportError:
            pass
    logs = [read_trial(p, allow_truncated=opts.allow_truncated, fsr_f_half_n=opts.fsr_f_half_n) for p in it]
    return calibrate_trials(logs, opts)
