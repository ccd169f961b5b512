"""Calibration report: before/after gait-cycle plots per channel, the actuator fit, a JSON summary."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from calibration.pipeline import CalibrationResult
from calibration.signals import first_order_lowpass

PLOTTED = ("ankle_angle_r", "ankle_velocity_r", "grf_r_vertical", "grf_l_vertical")   # the one-page overview
UNITS = {"ankle_angle_r": "rad", "ankle_velocity_r": "rad/s", "orthosis_angle": "rad",
         "orthosis_velocity": "rad/s", "grf_r_vertical": "BW", "grf_l_vertical": "BW"}


def summary(result: CalibrationResult) -> dict:
    """Plain-data summary of the fit (what the report's summary.json holds)."""
    act = result.actuator
    return {
        "calibration": result.calibration.to_dict(),
        "channels": {k: {"scale": f.scale, "offset": f.offset, "r2": f.r2, "residual": f.residual,
                         "fitted": f.fitted, "note": f.note} for k, f in result.fits.items()},
        "phase_shift_pct": result.phase_shift_pct,
        "cycles": [{"log": str(tr.log.path), "accepted": tr.cycles.n, "rejected": tr.cycles.rejected,
                    "mean_duration_s": float(np.mean(tr.cycles.durations)),
                    "mean_stance_fraction": float(np.mean(tr.cycles.stance_fraction)),
                    "truncated": tr.log.truncated} for tr in result.trials],
        "standing": None if result.standing is None else {
            "body_weight_n": result.standing.body_weight_n, "duration_s": result.standing.duration_s,
            "both_feet": result.standing.both_feet},
        "actuator": None if act is None else {
            "delay_s": act.delay_s, "time_constant_s": act.time_constant_s, "gain_n": act.gain_n,
            "offset_n": act.offset_n, "r2": act.r2, "delay_uncertainty_s": act.delay_uncertainty_s,
            "xcorr_delay_s": act.xcorr_delay_s, "bootstrap_cycles": act.n_cycles},
        "warnings": result.warnings,
    }


def channel_profiles(result: CalibrationResult) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, str]]:
    """Per calibrated channel with a reference profile: (reference, before, before std, note).

    "before" is the uncalibrated device value (identity map) over the gait cycle. A left foot without
    an insole is mirrored by the device from the right foot half a cycle earlier: its "before" is the
    right foot's profile shifted by 50 %.
    """
    from calibration.profile_fit import shift_profile

    ref = result.reference
    out = {}
    for name in result.fits:
        if name not in ref.profiles:
            continue
        if name in result.measured:
            out[name] = (ref.profile(name), result.measured[name], result.measured_std[name], "")
        elif name == "grf_l_vertical" and "grf_r_vertical" in result.measured:
            m = shift_profile(result.measured["grf_r_vertical"], ref.percent, 50.0)
            sd = shift_profile(result.measured_std["grf_r_vertical"], ref.percent, 50.0)
            mirrored = "mirrored" in result.fits[name].note
            out[name] = (ref.profile(name), m, sd, "" if mirrored else "mirrored from the right foot")
    return out


def _profile_axes(ax, pct, name, fit, reference, m, sd, ref_label, note, small=False):
    after = fit.scale * m + fit.offset
    ax.plot(pct, reference, "k-", lw=2, label=ref_label)
    ax.plot(pct, m, "C1--", label="before (uncalibrated)")
    ax.fill_between(pct, m - sd, m + sd, color="C1", alpha=0.15)
    ax.plot(pct, after, "C0-", label=f"after: {fit.scale:.3f} x {fit.offset:+.3f}")
    ax.fill_between(pct, after - abs(fit.scale) * sd, after + abs(fit.scale) * sd, color="C0", alpha=0.15)
    ax.set_xlabel("gait cycle (%)")
    ax.set_ylabel(f"{name} ({UNITS.get(name, '')})")
    res = reference - after
    sst = float(np.sum((reference - reference.mean()) ** 2))
    r2 = 1.0 - float(np.sum(res ** 2)) / sst if sst > 0 else 0.0
    extra = "; ".join(x for x in (fit.note, note) if x)
    ax.set_title(f"{name}: r2 {r2:.3f}, RMS {np.sqrt(np.mean(res ** 2)):.3g}" + (f"\n({extra})" if extra else ""),
                 fontsize=8 if small else 9)
    ax.legend(fontsize=7 if small else 8)


def write_report(result: CalibrationResult, out_dir: str | Path, dpi: int = 100) -> list[Path]:
    """Write PNG plots and summary.json into ``out_dir``; returns the files written.

    ``profile_<channel>.png``: before/after gait-cycle profile of every calibrated channel against the
    reference; ``profiles.png``: the same on one page; ``actuator_fit.png``: command, load-cell force and
    the identified model, and the delay scan.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    ref = result.reference
    pct = ref.percent
    ref_label = f"reference ({ref.source.split('/')[-1]})"
    chans = channel_profiles(result)
    for name, (reference, m, sd, note) in chans.items():
        fig, ax = plt.subplots(figsize=(7, 4))
        _profile_axes(ax, pct, name, result.fits[name], reference, m, sd, ref_label, note)
        fig.tight_layout()
        path = out / f"profile_{name}.png"
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        files.append(path)
    overview = [n for n in PLOTTED if n in chans]
    if overview:
        ncol = 2
        nrow = -(-len(overview) // ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(9, 3.2 * nrow), squeeze=False)
        for ax, name in zip(axes.ravel(), overview):
            reference, m, sd, note = chans[name]
            _profile_axes(ax, pct, name, result.fits[name], reference, m, sd, "reference", note, small=True)
        for ax in axes.ravel()[len(overview):]:
            ax.set_visible(False)
        fig.suptitle(f"calibration: {result.profile_cycles} gait cycles, phase shift {result.phase_shift_pct:+.2f} %",
                     fontsize=9)
        fig.tight_layout()
        path = out / "profiles.png"
        fig.savefig(path, dpi=int(dpi * 0.8))
        plt.close(fig)
        files.append(path)
    act = result.actuator
    if act is not None and result.actuator_segments:
        seg = result.actuator_segments[0]
        dt = seg.dt
        d = int(round(act.delay_s / dt))
        y = first_order_lowpass(seg.u, float(np.exp(-dt / act.time_constant_s)), y0=float(seg.u[0]))
        model = act.gain_n * np.concatenate((np.full(d, y[0]), y[: y.size - d])) + act.offset_n
        n = min(seg.u.size, int(round(4.0 / dt)))
        i0 = int(seg.cycle_bounds[0, 0]) if seg.cycle_bounds.size else 0
        sl = slice(i0, min(i0 + n, seg.u.size))
        tt = np.arange(sl.start, sl.stop) * dt
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6))
        ax1.plot(tt, seg.f[sl], color="0.6", lw=3.5, alpha=0.6, label="load cell (N)")
        ax1.plot(tt, model[sl], "C3", lw=1.2, label="model: delay + first-order lag")
        ax1b = ax1.twinx()
        ax1b.step(tt, seg.u[sl], "C0", where="post", lw=1, label="command (logged /action)")
        ax1b.set_ylabel("command (0..1)")
        ax1b.legend(loc="upper right", fontsize=8)
        ax1.set_xlabel("time (s)")
        ax1.set_ylabel("force (N)")
        ax1.set_title(f"delay {act.delay_s * 1e3:.1f} +- {act.delay_uncertainty_s * 1e3:.1f} ms, "
                      f"tau {act.time_constant_s * 1e3:.1f} ms, r2 {act.r2:.3f}", fontsize=9)
        ax1.legend(loc="upper left", fontsize=8)
        ax2.plot(act.sse_delays_s * 1e3, act.sse_curve, "C3.-")
        ax2.axvline(act.delay_s * 1e3, color="k", ls="--")
        ax2.set_xlabel("delay (ms)")
        ax2.set_ylabel("sum of squared force error (N^2)")
        fig.tight_layout()
        path = out / "actuator_fit.png"
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        files.append(path)
    path = out / "summary.json"
    path.write_text(json.dumps(summary(result), indent=1, default=float) + "\n")
    files.append(path)
    return files
