"""Least-squares scale and offset mapping a measured gait-cycle profile onto a reference profile."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ChannelFit:
    """``reference ~ scale * measured + offset``; r2 of the reference explained, residual RMS (obs units)."""

    name: str
    scale: float
    offset: float
    r2: float
    residual: float
    fitted: bool = True      # False: copied from another channel or identity (not fitted from this signal)
    note: str = ""


def fit_scale_offset(measured: np.ndarray, reference: np.ndarray, name: str = "") -> ChannelFit:
    """Fit ``reference = scale * measured + offset`` over matching profile points.

    Raises ValueError when the measured profile is flat (scale not identifiable).
    """
    m = np.asarray(measured, dtype=float).ravel()
    r = np.asarray(reference, dtype=float).ravel()
    if m.shape != r.shape:
        raise ValueError(f"{name}: profile shapes differ ({m.shape} vs {r.shape})")
    if np.ptp(m) <= 1e-12 * max(1.0, np.abs(m).max()):
        raise ValueError(f"{name}: the measured profile is flat; the sensor shows no gait modulation")
    a = np.column_stack([m, np.ones_like(m)])
    (scale, offset), *_ = np.linalg.lstsq(a, r, rcond=None)
    return _quality(name, float(scale), float(offset), m, r)


def _quality(name: str, scale: float, offset: float, m: np.ndarray, r: np.ndarray, fitted: bool = True,
             note: str = "") -> ChannelFit:
    res = r - (scale * m + offset)
    sst = float(np.sum((r - r.mean()) ** 2))
    r2 = 1.0 - float(np.sum(res**2)) / sst if sst > 0 else 0.0
    return ChannelFit(name, scale, offset, r2, float(np.sqrt(np.mean(res**2))), fitted, note)


def evaluate_map(measured: np.ndarray, reference: np.ndarray, scale: float, offset: float, name: str = "",
                 note: str = "") -> ChannelFit:
    """Quality of a given (not fitted) map on a profile pair."""
    m = np.asarray(measured, dtype=float).ravel()
    r = np.asarray(reference, dtype=float).ravel()
    return _quality(name, scale, offset, m, r, fitted=False, note=note)


def shift_profile(profile: np.ndarray, percent: np.ndarray, shift_pct: float) -> np.ndarray:
    """Periodic profile evaluated at ``percent + shift_pct`` (gait cycle 0..100 %, 100 % = 0 %)."""
    p = np.asarray(percent, dtype=float)
    y = np.asarray(profile, dtype=float)
    return np.interp(p + shift_pct, p[:-1], y[:-1], period=100.0)


def phase_alignment(measured: np.ndarray, reference: np.ndarray, percent: np.ndarray,
                    max_shift_pct: float = 5.0, step_pct: float = 0.05) -> float:
    """Shift (% of cycle) that best aligns a measured profile with the reference (least squares after an
    affine fit). Corrects a heel-strike definition that differs from the reference's."""
    shifts = np.arange(-max_shift_pct, max_shift_pct + step_pct / 2, step_pct)
    r = np.asarray(reference, dtype=float)
    best, best_sse = 0.0, np.inf
    for s in shifts:
        m = shift_profile(measured, percent, float(s))
        a = np.column_stack([m, np.ones_like(m)])
        _, res, *_ = np.linalg.lstsq(a, r, rcond=None)
        sse = float(res[0]) if res.size else float(np.sum((r - a @ np.linalg.lstsq(a, r, rcond=None)[0]) ** 2))
        if sse < best_sse:
            best, best_sse = float(s), sse
    return best
