"""Gait events from the vertical force of one foot (FSR heel + fore), and 0-100 % cycle normalisation.

Contact is detected with hysteresis: on above ``high`` and off below ``low``, both fractions of the
per-trial force range (robust percentiles), so the detector needs no units or absolute threshold.
Contacts shorter than the minimum stance, and gaps shorter than the minimum swing, are noise and are
removed. A gait cycle runs from one heel strike to the next; cycles whose duration is an outlier
(a missed step doubles a cycle, a stumble shortens one) or whose stance fraction is implausible are
rejected.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.errors import CalibrationError


@dataclass(frozen=True)
class GaitEventConfig:
    """Detector settings: thresholds as fractions of the force range, durations in s."""

    high_fraction: float = 0.20
    low_fraction: float = 0.08
    touch_fraction: float = 0.02          # heel strike / toe off are placed where the force crosses this
    min_stance_s: float = 0.20
    min_swing_s: float = 0.12
    max_cycle_s: float = 3.0
    duration_tolerance: float = 0.20      # reject cycles beyond +-20 % of the median duration
    stance_fraction_range: tuple[float, float] = (0.40, 0.85)
    min_cycles: int = 5
    max_gap_s: float = 0.05               # cycles with a logging gap longer than this are rejected


@dataclass(frozen=True)
class GaitCycles:
    """Detected events (s). ``start``/``end``/``toe_off`` describe accepted cycles; ``rejected`` counts
    cycles dropped as outliers; ``heel_strikes`` and ``toe_offs`` are all detected events."""

    heel_strikes: np.ndarray
    toe_offs: np.ndarray
    start: np.ndarray
    end: np.ndarray
    toe_off: np.ndarray
    rejected: int

    @property
    def n(self) -> int:
        return int(self.start.size)

    @property
    def durations(self) -> np.ndarray:
        return self.end - self.start

    @property
    def stance_fraction(self) -> np.ndarray:
        return (self.toe_off - self.start) / self.durations


def contact_state(force: np.ndarray, high: float, low: float) -> np.ndarray:
    """Boolean foot contact with hysteresis (on when > high, off when < low, else unchanged)."""
    f = np.asarray(force, dtype=float)
    label = np.full(f.size, -1, dtype=np.int8)
    label[f > high] = 1
    label[f < low] = 0
    known = np.flatnonzero(label >= 0)
    if known.size == 0:
        return np.zeros(f.size, dtype=bool)
    # forward fill: each sample takes the most recent decided label (start: the first decided one)
    idx = np.zeros(f.size, dtype=np.int64)
    idx[known] = known
    idx = np.maximum.accumulate(idx)
    idx[: known[0]] = known[0]
    return label[idx] == 1


def _intervals(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end indices (end exclusive) of True runs."""
    d = np.diff(state.astype(np.int8), prepend=0, append=0)
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def detect_gait_cycles(t: np.ndarray, force: np.ndarray, config: GaitEventConfig = GaitEventConfig(),
                       source: str = "log") -> GaitCycles:
    """Heel strikes, toe offs and accepted gait cycles from one foot's vertical force (any unit).

    Raises CalibrationError when no cycle is found or fewer than ``config.min_cycles`` survive.
    """
    t = np.asarray(t, dtype=float)
    f = np.asarray(force, dtype=float)
    good = np.isfinite(f)
    if good.sum() < 10:
        raise CalibrationError(f"{source}: the FSR force has no valid samples; check the insole cable")
    lo_p, hi_p = np.percentile(f[good], [2.0, 98.0])
    span = hi_p - lo_p
    if not span > 0:
        raise CalibrationError(
            f"{source}: no gait cycles found: the FSR force is constant (no steps, or the insole is "
            "disconnected); record walking trials with the right insole connected"
        )
    f = np.where(good, f, lo_p)
    state = contact_state(f, lo_p + config.high_fraction * span, lo_p + config.low_fraction * span)
    dt = float(np.median(np.diff(t)))
    on, off = _intervals(state)
    # fill short gaps (bounces in the FSR signal), then drop short contacts (spikes)
    if on.size > 1:
        gap = (on[1:] - off[:-1]) * dt
        keep = np.concatenate(([True], gap >= config.min_swing_s))
        on = on[keep]
        off = off[np.concatenate((keep[1:], [True]))]
    long_enough = (off - on) * dt >= config.min_stance_s
    on, off = on[long_enough], off[long_enough]
    # a contact running into the start or end of the log has no valid event at that side
    # move each heel strike back to where the force left the unloaded level, toe offs forward likewise
    touch = f <= lo_p + config.touch_fraction * span
    idx = np.arange(f.size)
    last_unloaded = np.maximum.accumulate(np.where(touch, idx, 0))
    next_unloaded = np.minimum.accumulate(np.where(touch, idx, f.size - 1)[::-1])[::-1]
    prev_off = np.concatenate(([0], off[:-1]))
    on = np.where(on > 0, np.maximum(last_unloaded[np.clip(on - 1, 0, None)] + 1, prev_off), on)
    off_q = np.clip(off, 0, f.size - 1)
    off = np.where(off < f.size, np.minimum(next_unloaded[off_q], np.append(on[1:], f.size)), off)
    hs_idx = on[on > 0]
    to_idx = off[off < f.size]
    heel_strikes = t[hs_idx]
    toe_offs = t[np.clip(to_idx, 0, f.size - 1)]
    if heel_strikes.size < 2:
        raise CalibrationError(
            f"{source}: no gait cycles found ({heel_strikes.size} heel strike(s) in "
            f"{t[-1] - t[0]:.1f} s); the log must contain walking with the right FSR insole connected: "
            "record walking trials (30 steps or more)"
        )
    start, end = heel_strikes[:-1], heel_strikes[1:]
    # toe off of each cycle: the first toe off after its heel strike, before the next heel strike
    k = np.searchsorted(toe_offs, start, side="right")
    has_to = k < toe_offs.size
    to = np.where(has_to, toe_offs[np.clip(k, 0, max(toe_offs.size - 1, 0))], np.nan) if toe_offs.size else \
        np.full(start.size, np.nan)
    dur = end - start
    plausible = (dur <= config.max_cycle_s) & np.isfinite(to) & (to < end)
    if plausible.any():
        med = float(np.median(dur[plausible]))
        plausible &= np.abs(dur - med) <= config.duration_tolerance * med
        sf = (to - start) / dur
        lo_sf, hi_sf = config.stance_fraction_range
        plausible &= (sf >= lo_sf) & (sf <= hi_sf)
    gaps = np.flatnonzero(np.diff(t) > config.max_gap_s)
    if gaps.size:
        g0, g1 = t[gaps], t[gaps + 1]
        first = np.searchsorted(g1, start, side="right")   # first gap ending after the cycle start
        hit = (first < g0.size) & (g0[np.clip(first, 0, max(g0.size - 1, 0))] < end)
        plausible &= ~hit
    n_ok = int(plausible.sum())
    if n_ok < config.min_cycles:
        raise CalibrationError(
            f"{source}: too few steps: {n_ok} valid gait cycle(s) (of {start.size} detected), need at "
            f"least {config.min_cycles}; record a longer walking trial (30 steps or more)"
        )
    return GaitCycles(heel_strikes, toe_offs, start[plausible], end[plausible], to[plausible],
                      int(start.size - n_ok))


def normalise_cycles(t: np.ndarray, x: np.ndarray, start: np.ndarray, end: np.ndarray,
                     n_points: int = 101) -> np.ndarray:
    """Signal ``x`` resampled at 0..100 % of each cycle: array (n_cycles, n_points)."""
    pct = np.linspace(0.0, 1.0, n_points)
    tq = start[:, None] + (end - start)[:, None] * pct[None, :]
    return np.interp(tq.ravel(), t, x).reshape(tq.shape)
