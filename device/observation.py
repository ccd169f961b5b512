"""From decoded sensor frames to the policy's 8-element observation (INTERFACES.md §3, §6).

Pipeline, one consistent MCU sample at a time:

1. `SampleAssembler` collects decoded sensor frames by their 12-bit `SampleId` and releases a sample
   only when every required frame of that id has arrived; older incomplete samples are dropped.
2. `sample_to_si` turns the DBC-decoded values into physical SI quantities (rad, N, N*m) with the
   sensor models of `device.sensors` (FSR conductance law, load-cell zero, FSR zero codes from the
   calibration).
3. `ObservationBuilder` derives what the hardware lacks (velocities by a 2nd-order low-pass
   differentiator; ankle = orthosis; left GRF mirrored, zero or measured; horizontal GRF = 0),
   normalises GRF by body weight (BW) and applies the calibration ``obs = scale * si + offset``.

Angles are rad (dorsiflexion +, plantarflexion -), velocities rad/s, forces N, GRF observations BW.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import NamedTuple, Optional

from device.calibration import Calibration
from device.config import SensorConfig
from device.sensors import (
    DBC_ENCODER_COUNTS_PER_REV,
    DBC_LOADCELL_N_PER_CODE,
    FSR_FULL_SCALE,
    SensorModelConfig,
    cable_force,
    cuff_wrench,
    encoder_angle,
    fsr_force,
)

__all__ = [
    "OBSERVATION_NAMES",
    "LowPassDifferentiator",
    "ObservationBuilder",
    "Sample",
    "SampleAssembler",
    "StrideTracker",
    "make_si_converter",
    "sample_to_si",
    "sensor_model_for",
]

OBSERVATION_NAMES: tuple[str, ...] = (
    "ankle_angle_r",
    "ankle_velocity_r",
    "orthosis_angle",
    "orthosis_velocity",
    "grf_r_vertical",
    "grf_r_horizontal",
    "grf_l_vertical",
    "grf_l_horizontal",
)

SAMPLE_ID_MOD = 4096


class Sample(NamedTuple):
    """One consistent MCU sample: decoded signals of every required frame, same `sample_id`.

    `t_ns`: receive time of the frame that completed it (host monotonic clock, ns). `frames` is None
    when the compiled receive path (`device.rx_kernel`) assembled it (its SI values come with it
    instead). (A tuple: one is built per sample in the control loop.)
    """

    sample_id: int
    t_ns: int
    frames: Optional[dict[str, dict[str, float]]]


class SampleAssembler:
    """Groups sensor frames by sample id; emits a `Sample` once all `required` frames are in.

    Frames of a sample older than the newest completed one are stale and ignored; incomplete
    samples older than a completed one are dropped (counted in `dropped_partial`).
    """

    def __init__(self, required: tuple[str, ...], optional: tuple[str, ...] = (), max_pending: int = 8) -> None:
        self.required = frozenset(required)
        self.accepted = self.required | frozenset(optional)
        self.max_pending = max_pending
        self._n_required = len(self.required)
        # sample id -> [frames by name, number of distinct required frames in it] (a count, not a
        # subset test per frame: `frozenset.issubset(dict)` builds a set each call, ~3 us)
        self._pending: dict[int, list] = {}
        self.last_id: Optional[int] = None
        self.completed = 0
        self.dropped_partial = 0
        self.stale_frames = 0

    def reset(self) -> None:
        """Forget the sample-id history (after a fault reset: a rebooted MCU restarts its ids at 0,
        which would otherwise read as stale until they pass the old ones, up to 2 s)."""
        self._pending.clear()
        self.last_id = None

    @staticmethod
    def _older(a: int, b: int) -> bool:
        """Whether sample id `a` is strictly older than `b` (mod 4096, half-range window)."""
        d = (b - a) % SAMPLE_ID_MOD
        return 0 < d < SAMPLE_ID_MOD // 2

    def add(self, name: str, sample_id: int, signals: dict[str, float], t_ns: int) -> Optional[Sample]:
        """Add one decoded frame; returns the completed `Sample`, or None."""
        if name not in self.accepted:
            return None
        last = self.last_id
        # stale: the newest completed id itself or older (mod 4096, half-range window; `_older` inline)
        if last is not None and (last - sample_id) % SAMPLE_ID_MOD < SAMPLE_ID_MOD // 2:
            self.stale_frames += 1
            return None
        pending = self._pending
        entry = pending.get(sample_id)
        if entry is None:
            if len(pending) >= self.max_pending:
                del pending[next(iter(pending))]
                self.dropped_partial += 1
            entry = pending[sample_id] = [{}, 0]
        frames = entry[0]
        if name not in frames and name in self.required:
            entry[1] += 1
        frames[name] = signals
        if entry[1] < self._n_required:
            return None
        del pending[sample_id]
        if pending:
            for sid in [s for s in pending if 0 < (sample_id - s) % SAMPLE_ID_MOD < SAMPLE_ID_MOD // 2]:
                del pending[sid]
                self.dropped_partial += 1
        self.last_id = sample_id
        self.completed += 1
        return Sample(sample_id, t_ns, frames)


def sensor_model_for(sensors: SensorConfig, calibration: Calibration) -> SensorModelConfig:
    """The `device.sensors` model parameters from the config plus the calibration's FSR zero codes."""
    return SensorModelConfig(
        encoder_zero_rad=sensors.encoder_zero_rad,
        encoder_sign=sensors.encoder_sign,
        loadcell_zero_code=sensors.loadcell_zero_code,
        fsr_f_half_n=sensors.fsr_f_half_n,
        fsr_zero_heel_code=calibration.fsr.zero_heel_code,
        fsr_zero_fore_code=calibration.fsr.zero_fore_code,
    )


def sample_to_si(sample: Sample, model: SensorModelConfig) -> dict[str, float]:
    """Physical SI values of one sample via `device.sensors`: rad, N, N*m (vertical GRF per FSR
    channel and per foot, N). Channels of absent optional frames are left out."""
    f = sample.frames
    si: dict[str, float] = {"orthosis_angle": encoder_angle(f["ENCODER"]["EncCount"], model)}
    lc = f.get("LOADCELL")
    if lc is not None:
        si["cable_force"] = cable_force(lc["LcCode"], model)
    ft = f.get("FT_CUFF")
    if ft is not None:
        si["cuff_fx"], si["cuff_fy"], si["cuff_mz"] = cuff_wrench(ft["FxCode"], ft["FyCode"], ft["MzCode"], model)
    fh = model.fsr_f_half_n
    r = f["FSR_RIGHT"]
    si["grf_r_heel"] = heel = fsr_force(r["HeelCode"], fh, model.fsr_zero_heel_code)
    si["grf_r_fore"] = fore = fsr_force(r["ForeCode"], fh, model.fsr_zero_fore_code)
    si["grf_r_total"] = heel + fore
    left = f.get("FSR_LEFT")
    if left is not None:
        si["grf_l_heel"] = heel = fsr_force(left["HeelCode"], fh, model.fsr_zero_heel_code)
        si["grf_l_fore"] = fore = fsr_force(left["ForeCode"], fh, model.fsr_zero_fore_code)
        si["grf_l_total"] = heel + fore
    return si


def make_si_converter(model: SensorModelConfig) -> Callable[[dict], dict[str, float]]:
    """``convert(sample.frames) -> si``: `sample_to_si` with the model's constants bound once and the
    scalar sensor laws inlined (the control loop converts every sample). Same formulas, operation for
    operation, so the values are identical (tests compare them)."""
    enc_scale = DBC_ENCODER_COUNTS_PER_REV / model.encoder_counts_per_rev
    enc_sign, enc_zero = model.encoder_sign, model.encoder_zero_rad
    lc_zero, lc_npc, lc_dbc = model.loadcell_zero_code, model.loadcell_n_per_code, DBC_LOADCELL_N_PER_CODE
    bx, by, bm = model.ft_bias_fx_n, model.ft_bias_fy_n, model.ft_bias_mz_nm
    fh, zh, zf = model.fsr_f_half_n, model.fsr_zero_heel_code, model.fsr_zero_fore_code
    top = FSR_FULL_SCALE - 1

    def fsr(code: float, zero: int) -> float:
        c = code - zero
        if c < 0:
            c = 0
        elif c > top:
            c = top
        return fh * c / (FSR_FULL_SCALE - c)

    def convert(f: dict) -> dict[str, float]:
        si = {"orthosis_angle": enc_sign * (f["ENCODER"]["EncCount"] * enc_scale - enc_zero)}
        lc = f.get("LOADCELL")
        if lc is not None:
            si["cable_force"] = (round(lc["LcCode"] / lc_dbc) - lc_zero) * lc_npc
        ft = f.get("FT_CUFF")
        if ft is not None:
            si["cuff_fx"] = ft["FxCode"] - bx
            si["cuff_fy"] = ft["FyCode"] - by
            si["cuff_mz"] = ft["MzCode"] - bm
        r = f["FSR_RIGHT"]
        si["grf_r_heel"] = heel = fsr(r["HeelCode"], zh)
        si["grf_r_fore"] = fore = fsr(r["ForeCode"], zf)
        si["grf_r_total"] = heel + fore
        left = f.get("FSR_LEFT")
        if left is not None:
            si["grf_l_heel"] = heel = fsr(left["HeelCode"], zh)
            si["grf_l_fore"] = fore = fsr(left["ForeCode"], zf)
            si["grf_l_total"] = heel + fore
        return si

    return convert


class LowPassDifferentiator:
    """Velocity of a sampled signal through a 2nd-order low-pass (Butterworth, zeta = 1/sqrt(2)).

    State-variable filter ``y'' = wc^2 (u - y) - 2 zeta wc y'``; the output is ``y'`` (units of u per s).
    Integrated semi-implicitly with sub-steps so that ``wc * h <= 0.25`` for any sample spacing.
    """

    __slots__ = ("_init", "_wc", "_wc2", "_zw2", "v", "y")

    def __init__(self, cutoff_hz: float) -> None:
        self._wc = 2.0 * math.pi * cutoff_hz
        self._wc2 = self._wc * self._wc
        self._zw2 = 2.0 * math.sqrt(0.5) * self._wc
        self.y = 0.0
        self.v = 0.0
        self._init = False

    def reset(self, u: float) -> None:
        self.y, self.v, self._init = u, 0.0, True

    def update(self, u: float, dt: float) -> float:
        """Feed sample `u` taken `dt` s after the previous one; returns the filtered derivative."""
        if not self._init:
            self.reset(u)
            return 0.0
        if dt <= 0.0:
            return self.v
        if self._zw2 * dt > 80.0:  # a gap of zeta*wc*dt > 40: the state would have settled on u to e^-40;
            self.reset(u)           # restart there (bounds the sub-steps to < 230 for any gap)
            return 0.0
        n = int(self._wc * dt / 0.25) + 1
        h = dt / n
        y, v, wc2, zw2 = self.y, self.v, self._wc2, self._zw2
        for _ in range(n):
            v += h * (wc2 * (u - y) - zw2 * v)
            y += h * v
        self.y, self.v = y, v
        return v


class StrideTracker:
    """Right heel strikes from the vertical GRF (BW) and the stride period (s).

    A heel strike is a rising crossing of `threshold_bw`; the detector re-arms once the GRF falls
    below half of it. Strides shorter than `min_stride_s` are ignored; the period is the median of
    the last three strides (or `default_stride_s` before any).
    """

    __slots__ = ("_armed", "_median", "_strides", "default_stride_s", "last_strike_s", "min_stride_s",
                 "threshold_bw")

    def __init__(self, threshold_bw: float, default_stride_s: float, min_stride_s: float = 0.4) -> None:
        self.threshold_bw = threshold_bw
        self.default_stride_s = default_stride_s
        self.min_stride_s = min_stride_s
        self.last_strike_s: Optional[float] = None
        self._armed = False
        self._strides: deque[float] = deque(maxlen=3)
        self._median: Optional[float] = None  # of _strides, recomputed when a stride is added

    @property
    def stride_s(self) -> float:
        m = self._median
        return self.default_stride_s if m is None else m

    @property
    def strides_seen(self) -> int:
        return len(self._strides)

    def update(self, t_s: float, grf_bw: float) -> bool:
        """Feed one sample; returns True when it is a heel strike."""
        if not self._armed:
            if grf_bw < 0.5 * self.threshold_bw:
                self._armed = True
            return False
        if grf_bw < self.threshold_bw:
            return False
        self._armed = False
        last = self.last_strike_s
        if last is not None:
            stride = t_s - last
            if stride < self.min_stride_s:
                return False
            if stride < 3.0 * self.stride_s + 1.0:  # a long pause (standing) is not a stride
                st = self._strides
                st.append(stride)
                self._median = sorted(st)[len(st) // 2]
        self.last_strike_s = t_s
        return True


class _Mirror:
    """The right vertical GRF `lag_s` ago (s; BW), for the left foot mirrored half a cycle later."""

    __slots__ = ("_buf", "_maxlen")

    def __init__(self, maxlen: int = 8192) -> None:
        self._buf: deque[tuple[float, float]] = deque()
        self._maxlen = maxlen

    def push_and_get(self, t_s: float, value: float, lag_s: float) -> float:
        buf = self._buf
        buf.append((t_s, value))
        if len(buf) > self._maxlen:
            buf.popleft()
        t_query = t_s - lag_s
        if buf[0][0] > t_query:
            return 0.0  # not enough history yet: treat the other foot as unloaded
        while len(buf) > 1 and buf[1][0] <= t_query:
            buf.popleft()
        return buf[0][1]


class ObservationBuilder:
    """Turns consecutive samples into the 8-element observation (as a list of floats).

    `update()` must see every consistent sample in order (the velocity filter integrates them).
    `si` holds the last physical SI values (rad, rad/s, N, N*m) plus the derived orthosis velocity;
    `named()` maps the observation names to the last observation values (rad, rad/s, BW).
    """

    def __init__(self, sensors: SensorConfig, calibration: Calibration, nominal_dt_s: float = 0.002) -> None:
        self.sensors = sensors
        self.calibration = calibration
        self.body_weight_n = calibration.body_weight_n
        self.model = sensor_model_for(sensors, calibration)
        self._to_si = make_si_converter(self.model)
        self._vel = LowPassDifferentiator(sensors.velocity_cutoff_hz)
        self.stride = StrideTracker(sensors.heel_strike_bw, sensors.default_stride_s)
        self._mirror = _Mirror()
        self._mcu_dt = None if sensors.mcu_rate_hz is None else 1.0 / sensors.mcu_rate_hz
        self._nominal_dt = nominal_dt_s
        self._period_est: Optional[float] = None
        self._est_from: tuple[int, int] = (0, 0)
        self._last_id: Optional[int] = None
        self._t_s = 0.0
        self._last_t_ns: Optional[int] = None
        ch = calibration.channel
        self._affine = [(ch(n).scale, ch(n).offset) for n in OBSERVATION_NAMES]
        self._identity = all(s == 1.0 and o == 0.0 for s, o in self._affine)  # skip the affine map
        self.si: dict[str, float] = {}
        self.values: list[float] = [0.0] * len(OBSERVATION_NAMES)
        self.t_s = 0.0

    def _advance_time(self, sample: Sample) -> float:
        """Advance the sample clock; returns the spacing dt (s) to the previous sample.

        dt = (sample-id steps) x MCU sample period. The period is `sensors.mcu_rate_hz` when set,
        else estimated from arrival times over sample-id steps (samples drained in the same control
        period arrive together, so arrival-time differences alone would read 0 for all but one).
        """
        sid, t_ns = sample.sample_id, sample.t_ns
        if self._last_t_ns is None:
            self._last_t_ns, self._last_id, self._est_from = t_ns, sid, (t_ns, 0)
            return 0.0
        steps = (sid - self._last_id) % SAMPLE_ID_MOD
        self._last_t_ns, self._last_id = t_ns, sid
        period = self._mcu_dt
        if period is None:
            t_from, n_from = self._est_from
            n = n_from + steps
            span = t_ns - t_from
            if span >= 20_000_000 and n > 0:  # re-estimate over >= 20 ms of samples
                measured = span * 1e-9 / n
                est = self._period_est
                self._period_est = measured if est is None else 0.9 * est + 0.1 * measured
                self._est_from = (t_ns, 0)
            else:
                self._est_from = (t_from, n)
            period = self._period_est if self._period_est is not None else self._nominal_dt
        dt = steps * period
        self._t_s += dt
        return dt

    def update(self, sample: Sample, si: Optional[dict[str, float]] = None) -> list[float]:
        """Consume one consistent sample; returns the observation in INTERFACES.md §3 order. `si`: the
        sample already in SI units (`make_si_converter`'s values, e.g. from `device.rx_kernel`); it
        becomes `self.si`."""
        if si is None:
            si = self._to_si(sample.frames)
        dt = self._advance_time(sample)
        t = self.t_s = self._t_s
        angle = si["orthosis_angle"]
        vel = self._vel.update(angle, dt)
        si["orthosis_velocity"] = vel
        bw = self.body_weight_n
        grf_r = si["grf_r_total"] / bw
        self.stride.update(t, grf_r)
        mode = self.sensors.left_grf
        if mode == "fsr":
            grf_l = si["grf_l_total"] / bw
        elif mode == "mirror":
            grf_l = self._mirror.push_and_get(t, grf_r, 0.5 * self.stride.stride_s)
        else:
            grf_l = 0.0
        if self._identity:
            out = [angle, vel, angle, vel, grf_r, 0.0, grf_l, 0.0]
        else:
            raw = (angle, vel, angle, vel, grf_r, 0.0, grf_l, 0.0)
            out = [s * x + o for (s, o), x in zip(self._affine, raw)]
        self.values = out
        self.si = si
        return out

    def named(self) -> dict[str, float]:
        """The last observation by name."""
        return dict(zip(OBSERVATION_NAMES, self.values))
