"""Actuator-delay compensation applied to the observation before the policy sees it.

The pneumatic actuator responds `tau` seconds late (calibration `actuator.delay_s`). Three modes:

* ``none``: the observation passes unchanged.
* ``scale_shift`` (the paper's hardware practice): the angle channels (ankle, orthosis) and the
  vertical GRF channels are scaled and shifted, ``obs' = scale * obs + shift``. With scales > 1 the
  policy's thresholds (high action above ~0.13 rad at >= ~0.6 BW) are crossed earlier in the gait
  cycle, so the action fires earlier.
* ``predictive``: the observation is replaced by an estimate of itself `tau` ahead, so that
  ``policy(obs_hat(t)) ~ policy(obs(t + tau))`` and the command leads by `tau`. Two estimators:
  ``phase``: gait phase from right heel strikes (FSR) plus a per-cycle template of every channel
  (learnt online from the previous strides); ``obs_hat = obs(t) + T(phase + tau/stride) - T(phase)``.
  Until a template exists (first strides) or when walking stops, it falls back to ``poly``.
  ``poly``: a least-squares polynomial over the last `poly_window_s`, evaluated `tau` ahead.

Time `t_s` in seconds of sample time; observations in the policy contract's units (rad, rad/s, BW).
"""

from __future__ import annotations

from typing import Optional, Protocol

import numpy as np

from device.config import DelayConfig, PredictiveConfig, ScaleShiftConfig
from device.observation import StrideTracker

__all__ = [
    "DelayCompensator",
    "NoCompensation",
    "PhasePredictor",
    "PolynomialPredictor",
    "ScaleShift",
    "extrapolation_weights",
    "make_compensator",
]

ANGLE_CHANNELS = (0, 2)  # ankle_angle_r, orthosis_angle
GRF_VERTICAL_CHANNELS = (4, 6)  # grf_r_vertical, grf_l_vertical
GRF_R_VERTICAL = 4


class DelayCompensator(Protocol):
    """Maps the observation at sample time `t_s` to the one the policy is fed."""

    tau_s: float

    def apply(self, t_s: float, obs: list[float]) -> list[float]: ...


class NoCompensation:
    """Mode ``none``."""

    tau_s = 0.0

    def apply(self, t_s: float, obs: list[float]) -> list[float]:
        return obs


class ScaleShift:
    """Mode ``scale_shift``: ``obs' = scale * obs + shift`` on angle and vertical-GRF channels."""

    def __init__(self, cfg: ScaleShiftConfig, tau_s: float = 0.0) -> None:
        self.tau_s = tau_s
        self._ops = [(i, cfg.angle_scale, cfg.angle_shift_rad) for i in ANGLE_CHANNELS] + [
            (i, cfg.grf_scale, cfg.grf_shift_bw) for i in GRF_VERTICAL_CHANNELS
        ]
        self._out = [0.0] * 8

    def apply(self, t_s: float, obs: list[float]) -> list[float]:
        out = self._out
        out[:] = obs
        for i, s, b in self._ops:
            out[i] = s * obs[i] + b
        return out


def extrapolation_weights(n: int, order: int, dt: float, tau: float) -> np.ndarray:
    """Weights w (oldest first) so that ``w @ x[-n:]`` is the degree-`order` least-squares
    polynomial through n samples spaced `dt` s, evaluated `tau` s after the newest sample."""
    t = (np.arange(n, dtype=np.float64) - (n - 1)) * dt  # newest sample at t = 0
    scale = max(dt * (n - 1), 1e-9)
    vander = np.vander(t / scale, order + 1, increasing=True)
    target = np.vander(np.array([tau / scale]), order + 1, increasing=True)[0]
    return target @ np.linalg.pinv(vander)


class PolynomialPredictor:
    """Local polynomial extrapolation tau ahead (mode ``predictive``, method ``poly``).

    Weights are precomputed for the running median sample spacing and refreshed when it changes by
    more than 5 %. Until the window is full the observation passes unchanged.
    """

    def __init__(self, cfg: PredictiveConfig, tau_s: float, nominal_dt_s: float) -> None:
        self.tau_s = tau_s
        self.cfg = cfg
        self._dt = nominal_dt_s
        self._n = max(cfg.poly_order + 2, int(round(cfg.poly_window_s / nominal_dt_s)) + 1)
        self._w = extrapolation_weights(self._n, cfg.poly_order, self._dt, tau_s)
        self._buf = np.zeros((2 * self._n, 8))
        self._i = 0
        self._count = 0
        self._last_t: Optional[float] = None
        self._dts: list[float] = []

    def _track_dt(self, t_s: float) -> None:
        if self._last_t is not None:
            d = t_s - self._last_t
            if d > 0:
                self._dts.append(d)
                if len(self._dts) >= 64:
                    med = float(np.median(self._dts))
                    self._dts.clear()
                    if abs(med - self._dt) > 0.05 * self._dt:
                        self._dt = med
                        self._w = extrapolation_weights(self._n, self.cfg.poly_order, med, self.tau_s)
        self._last_t = t_s

    def apply(self, t_s: float, obs: list[float]) -> list[float]:
        self._track_dt(t_s)
        n, i = self._n, self._i
        buf = self._buf
        buf[i] = obs
        buf[i + n] = obs
        self._i = (i + 1) % n
        self._count += 1
        if self._count < n:
            return obs
        return (self._w @ buf[self._i : self._i + n]).tolist()


class PhasePredictor:
    """Gait-phase template prediction tau ahead (mode ``predictive``, method ``phase``)."""

    def __init__(
        self,
        cfg: PredictiveConfig,
        tau_s: float,
        nominal_dt_s: float,
        heel_strike_bw: float,
        default_stride_s: float,
    ) -> None:
        self.tau_s = tau_s
        self.bins = cfg.template_bins
        self.alpha = cfg.template_alpha
        self.tracker = StrideTracker(heel_strike_bw, default_stride_s)
        self.fallback = PolynomialPredictor(cfg, tau_s, nominal_dt_s)
        self.template: Optional[np.ndarray] = None  # (bins + 1, 8), periodic: row bins == row 0
        self._grid = np.arange(self.bins) / self.bins
        self._ts: list[float] = []
        self._xs: list[list[float]] = []
        self._stride_start: Optional[float] = None
        self.used_template = False

    def _learn_stride(self, t_end: float) -> None:
        """Resample the stride just finished onto the phase grid and blend it into the template."""
        start = self._stride_start
        if start is None or len(self._ts) < 8:
            return
        duration = t_end - start
        if not (self.tracker.min_stride_s <= duration <= 3.0 * self.tracker.stride_s + 1.0):
            return
        phase = (np.asarray(self._ts) - start) / duration
        xs = np.asarray(self._xs)
        new = np.empty((self.bins + 1, xs.shape[1]))
        for c in range(xs.shape[1]):
            new[: self.bins, c] = np.interp(self._grid, phase, xs[:, c])
        new[self.bins] = new[0]
        if self.template is None:
            self.template = new
        else:
            self.template = self.alpha * new + (1.0 - self.alpha) * self.template

    def _at(self, phase: float) -> np.ndarray:
        x = (phase % 1.0) * self.bins
        i = int(x)
        f = x - i
        tm = self.template
        return tm[i] * (1.0 - f) + tm[i + 1] * f

    def apply(self, t_s: float, obs: list[float]) -> list[float]:
        fallback = self.fallback.apply(t_s, obs)
        if self.tracker.update(t_s, obs[GRF_R_VERTICAL]):
            self._learn_stride(t_s)
            self._stride_start = t_s
            self._ts.clear()
            self._xs.clear()
        if self._stride_start is not None:
            self._ts.append(t_s)
            self._xs.append(list(obs))
        self.used_template = False
        if self.template is None or self._stride_start is None:
            return fallback
        stride = self.tracker.stride_s
        phase = (t_s - self._stride_start) / stride
        if phase > 1.3:  # overdue heel strike: not walking steadily, the template does not apply
            return fallback
        self.used_template = True
        ahead = self._at(phase + self.tau_s / stride) - self._at(phase)
        return (np.asarray(obs) + ahead).tolist()


def make_compensator(
    cfg: DelayConfig,
    tau_s: float,
    nominal_dt_s: float,
    heel_strike_bw: float = 0.2,
    default_stride_s: float = 1.1,
) -> DelayCompensator:
    """The compensator the config selects. `tau_s`: actuator delay (s), config override first."""
    tau = cfg.predictive.tau_s if cfg.predictive.tau_s is not None else tau_s
    if cfg.mode == "none":
        return NoCompensation()
    if cfg.mode == "scale_shift":
        return ScaleShift(cfg.scale_shift, tau)
    if cfg.predictive.method == "poly":
        return PolynomialPredictor(cfg.predictive, tau, nominal_dt_s)
    return PhasePredictor(cfg.predictive, tau, nominal_dt_s, heel_strike_bw, default_stride_s)
