"""Pure signal helpers: FSR sensor model, uniform resampling, first-order low-pass (numpy only)."""

from __future__ import annotations

import numpy as np

FSR_FULL_SCALE = 4095
FSR_F_HALF_N = 600.0  # nominal half-scale force of the FSR conductance law (INTERFACES.md section 6), N


def fsr_force(code: np.ndarray, zero_code: float = 0.0, f_half_n: float = FSR_F_HALF_N) -> np.ndarray:
    """Device inverse of the FSR law: F = F_half * c / (4095 - c), c = code - zero clipped to 0..4094 (N)."""
    c = np.clip(np.asarray(code, dtype=float) - zero_code, 0.0, FSR_FULL_SCALE - 1)
    return f_half_n * c / (FSR_FULL_SCALE - c)


def fsr_code(force_n: np.ndarray, zero_code: float = 0.0, f_half_n: float = FSR_F_HALF_N) -> np.ndarray:
    """Forward FSR law (ADC code, float): 4095 * F / (F + F_half) + zero, F clipped at 0."""
    f = np.maximum(np.asarray(force_n, dtype=float), 0.0)
    return FSR_FULL_SCALE * f / (f + f_half_n) + zero_code


def uniform_grid(t: np.ndarray) -> tuple[np.ndarray, float]:
    """A uniform time grid (s) spanning ``t`` at its median sample interval; returns (grid, dt)."""
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        raise ValueError("sample times must increase")
    n = int(np.floor((t[-1] - t[0]) / dt)) + 1
    return t[0] + dt * np.arange(n), dt


def zero_order_hold(t_src: np.ndarray, values: np.ndarray, t_dst: np.ndarray, before: float = 0.0) -> np.ndarray:
    """Value of a piecewise-constant signal (each value holds until the next) at ``t_dst``."""
    idx = np.searchsorted(t_src, t_dst, side="right") - 1
    out = np.where(idx >= 0, values[np.clip(idx, 0, None)], before)
    return out.astype(float)


def first_order_lowpass(x: np.ndarray, alpha: float, y0: float = 0.0, block: int | None = None) -> np.ndarray:
    """y[k] = alpha * y[k-1] + (1 - alpha) * x[k] (y[-1] = y0), vectorised in blocks.

    Discrete first-order lag; for a time constant tau and step dt, alpha = exp(-dt / tau). The block
    length keeps alpha^-block below e^40 (default: as long as that allows, 8..2048 samples).
    """
    x = np.asarray(x, dtype=float)
    n = x.size
    if n == 0:
        return x.copy()
    if not 0.0 <= alpha < 1.0:
        raise ValueError(f"alpha must be in [0, 1), got {alpha}")
    if alpha == 0.0:
        return x.copy()
    if block is None:
        block = int(np.clip(40.0 / -np.log(alpha), 8, 2048))
    nb = -(-n // block)
    xp = np.zeros(nb * block)
    xp[:n] = x
    xb = xp.reshape(nb, block)
    i = np.arange(block)
    pw = alpha ** i                       # alpha^i
    inv = alpha ** (-i.astype(float))     # alpha^-i (bounded: block is short)
    z = pw * np.cumsum((1.0 - alpha) * xb * inv, axis=1)   # zero-state response inside each block
    carry = alpha ** block
    last = z[:, -1]
    state = np.empty(nb)                  # filter state at the end of each block
    s = y0
    for b in range(nb):
        s = carry * s + last[b]
        state[b] = s
    prev = np.concatenate(([y0], state[:-1]))
    y = z + np.outer(prev, alpha * pw)    # add the free response of the carried-in state
    return y.reshape(-1)[:n]
