"""Body weight and FSR zero codes: quiet standing segments and the unloaded (swing) foot."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StandingConfig:
    """Quiet standing = blocks where the joint and the load are still and the foot is loaded."""

    block_s: float = 0.5
    max_angle_std_rad: float = 0.006
    max_force_std_fraction: float = 0.03     # of the trial's force range
    min_force_fraction: float = 0.2          # mean right-foot force above this fraction of the range
    min_total_s: float = 2.0


@dataclass(frozen=True)
class StandingEstimate:
    """Body weight (N, nominal FSR law) from quiet standing: total of both feet, or twice the right foot
    when the left insole is absent; ``segments`` are (start, end) times (s)."""

    body_weight_n: float
    duration_s: float
    segments: tuple[tuple[float, float], ...]
    both_feet: bool


def find_quiet_standing(t: np.ndarray, angle: np.ndarray, force_r: np.ndarray, force_l: np.ndarray | None,
                        config: StandingConfig = StandingConfig()) -> StandingEstimate | None:
    """Quiet standing segments and the body weight they show; None when there are too few."""
    dt = float(np.median(np.diff(t)))
    q = max(2, int(round(config.block_s / dt)))
    nb = t.size // q
    if nb < 1:
        return None
    lo, hi = np.percentile(force_r, [2.0, 98.0])
    span = hi - lo
    if not span > 0:
        return None
    a = angle[: nb * q].reshape(nb, q)
    fr = force_r[: nb * q].reshape(nb, q)
    still = (a.std(axis=1) < config.max_angle_std_rad) & (fr.std(axis=1) < config.max_force_std_fraction * span)
    loaded = fr.mean(axis=1) > lo + config.min_force_fraction * span
    total = fr.mean(axis=1)
    both = force_l is not None
    if both:
        fl = force_l[: nb * q].reshape(nb, q)
        still &= fl.std(axis=1) < config.max_force_std_fraction * span
        total = total + fl.mean(axis=1)
    else:
        total = 2.0 * total
    ok = still & loaded
    if ok.sum() * q * dt < config.min_total_s:
        return None
    idx = np.flatnonzero(ok)
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate(([idx[0]], idx[breaks + 1]))
    ends = np.concatenate((idx[breaks], [idx[-1]]))
    segs = tuple((float(t[s * q]), float(t[min((e + 1) * q, t.size - 1)])) for s, e in zip(starts, ends))
    return StandingEstimate(float(np.median(total[ok])), float(ok.sum() * q * dt), segs, both)


def swing_zero_code(t: np.ndarray, code: np.ndarray, toe_off: np.ndarray, next_strike: np.ndarray) -> int:
    """FSR code of the unloaded foot: median over the middle 60 % of every swing phase (ADC code)."""
    a = toe_off + 0.2 * (next_strike - toe_off)
    b = toe_off + 0.8 * (next_strike - toe_off)
    ia = np.searchsorted(t, a)
    ib = np.searchsorted(t, b)
    parts = [code[i:j] for i, j in zip(ia, ib) if j > i]
    if not parts:
        return 0
    return int(np.clip(round(float(np.median(np.concatenate(parts)))), 0, 4094))
