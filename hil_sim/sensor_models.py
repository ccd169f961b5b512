"""Sensor models: noise-free `SensorTruth` (SI) -> the raw integer codes the MCU puts on CAN.

Nominal laws are those of INTERFACES.md §6; every parameter is configurable so the simulator's "true"
sensors can differ from the nominal ones the device assumes (that gap is what calibration measures).
Noise is Gaussian, drawn from one seeded `numpy.random.Generator`, so a seed fixes every code.
Codes saturate at their field width (signed or unsigned) like a real ADC.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from hil_sim.plant import SensorTruth

ENCODER_BITS = 16     # EncCount field (signed)
LOADCELL_BITS = 24    # LcCode (signed)
FT_FORCE_BITS = 14    # FxCode, FyCode (signed)
FT_MOMENT_BITS = 12   # MzCode (signed)
FSR_BITS = 12         # HeelCode, ForeCode (unsigned)

#: Raw sensor signal -> (frame, field bits, signed). FSR_LEFT shares the FSR_RIGHT signal names, so
#: fault scripts name the frame explicitly for it.
SIGNAL_FIELDS: dict[str, tuple[str, int, bool]] = {
    "EncCount": ("ENCODER", ENCODER_BITS, True),
    "LcCode": ("LOADCELL", LOADCELL_BITS, True),
    "FxCode": ("FT_CUFF", FT_FORCE_BITS, True),
    "FyCode": ("FT_CUFF", FT_FORCE_BITS, True),
    "MzCode": ("FT_CUFF", FT_MOMENT_BITS, True),
    "HeelCode": ("FSR_RIGHT", FSR_BITS, False),
    "ForeCode": ("FSR_RIGHT", FSR_BITS, False),
}


def saturate_signed(code: float, bits: int) -> int:
    """Round and clip to a two's-complement field of `bits` bits."""
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    if not math.isfinite(code):
        return hi if code > 0 else lo
    return int(min(hi, max(lo, round(code))))


def saturate_unsigned(code: float, bits: int) -> int:
    hi = (1 << bits) - 1
    if not math.isfinite(code):
        return hi if code > 0 else 0
    return int(min(hi, max(0, round(code))))


@dataclass(frozen=True)
class EncoderModel:
    """14-bit absolute encoder on the orthosis joint: angle (rad) -> counts (signed 16-bit field)."""

    counts_per_rev: int = 16384
    offset_rad: float = 0.0          # mounting offset (true angle + offset is what the disc reads)
    noise_counts: float = 0.0        # std of the read noise, counts

    def code(self, angle_rad: float, noise: float = 0.0) -> int:
        lsb = 2.0 * math.pi / self.counts_per_rev
        return saturate_signed((angle_rad + self.offset_rad) / lsb + self.noise_counts * noise, ENCODER_BITS)


@dataclass(frozen=True)
class LoadCellModel:
    """Cable load cell + 24-bit ADC: code = gain * F / n_per_code + zero_code (+ noise)."""

    n_per_code: float = 0.0001
    gain: float = 1.0
    zero_code: int = 0
    noise_n: float = 0.0

    def code(self, force_n: float, noise: float = 0.0) -> int:
        return saturate_signed((self.gain * force_n + self.noise_n * noise) / self.n_per_code + self.zero_code,
                               LOADCELL_BITS)


@dataclass(frozen=True)
class ForceTorqueModel:
    """Cuff F/T sensor, linear: Fx, Fy at n_per_code (14-bit), Mz at nm_per_code (12-bit)."""

    n_per_code: float = 0.1
    nm_per_code: float = 0.02
    gain: float = 1.0
    noise_n: float = 0.0
    noise_nm: float = 0.0

    def codes(self, fx: float, fy: float, mz: float, noise: tuple[float, float, float] = (0.0, 0.0, 0.0)
              ) -> tuple[int, int, int]:
        return (
            saturate_signed((self.gain * fx + self.noise_n * noise[0]) / self.n_per_code, FT_FORCE_BITS),
            saturate_signed((self.gain * fy + self.noise_n * noise[1]) / self.n_per_code, FT_FORCE_BITS),
            saturate_signed((self.gain * mz + self.noise_nm * noise[2]) / self.nm_per_code, FT_MOMENT_BITS),
        )


@dataclass(frozen=True)
class FsrModel:
    """One insole FSR channel: saturating conductance law code = 4095 F / (F + f_half) + zero_code."""

    f_half_n: float = 600.0
    zero_code: int = 0
    noise_codes: float = 0.0

    def code(self, force_n: float, noise: float = 0.0) -> int:
        f = max(0.0, force_n) if math.isfinite(force_n) else 0.0
        full = (1 << FSR_BITS) - 1
        return saturate_unsigned(full * f / (f + self.f_half_n) + self.zero_code + self.noise_codes * noise, FSR_BITS)


def fsr_force(code: float, f_half_n: float = 600.0) -> float:
    """Nominal device inverse of `FsrModel.code`: code (clipped to 4094) -> force, N."""
    c = min(4094.0, max(0.0, code))
    return f_half_n * c / (4095.0 - c)


@dataclass(frozen=True)
class SensorModels:
    """All sensor models of the orthosis; `fsr_left` None = no left insole (FSR_LEFT not sent)."""

    encoder: EncoderModel = field(default_factory=EncoderModel)
    loadcell: LoadCellModel = field(default_factory=LoadCellModel)
    ft: ForceTorqueModel = field(default_factory=ForceTorqueModel)
    fsr_heel: FsrModel = field(default_factory=FsrModel)
    fsr_fore: FsrModel = field(default_factory=FsrModel)
    fsr_left: bool = True

    @staticmethod
    def from_dict(d: dict | None) -> SensorModels:
        """Build from a YAML mapping like `{encoder: {noise_counts: 0.5}, fsr_left: false}`; rejects typos."""
        d = dict(d or {})
        kinds = {"encoder": EncoderModel, "loadcell": LoadCellModel, "ft": ForceTorqueModel,
                 "fsr_heel": FsrModel, "fsr_fore": FsrModel}
        kwargs: dict = {}
        for key, value in d.items():
            if key == "fsr_left":
                if not isinstance(value, bool):
                    raise ValueError(f"sensors.fsr_left must be true or false, got {value!r}")
                kwargs[key] = value
            elif key in kinds:
                kwargs[key] = _build(kinds[key], value, f"sensors.{key}")
            else:
                raise ValueError(f"unknown sensor model {key!r}; expected one of {sorted(kinds) + ['fsr_left']}")
        return SensorModels(**kwargs)


def _build(cls, value, where: str):
    if not isinstance(value, dict):
        raise ValueError(f"{where} must be a mapping of parameters, got {value!r}")
    names = {f.name for f in fields(cls)}
    unknown = set(value) - names
    if unknown:
        raise ValueError(f"{where}: unknown parameter(s) {sorted(unknown)}; valid: {sorted(names)}")
    try:
        return cls(**{k: type(getattr(cls(), k))(v) for k, v in value.items()})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: bad value ({exc})") from None


@dataclass(frozen=True)
class RawSample:
    """Raw codes of one MCU acquisition instant, per CAN frame: frame name -> {signal: integer code}."""

    frames: dict[str, dict[str, int]]


class SensorSuite:
    """Seeded sampler: `sample(truth)` -> `RawSample` with one set of codes per sensor frame."""

    def __init__(self, models: SensorModels | None = None, seed: int | None = 0):
        self.models = models or SensorModels()
        self.reset(seed)

    def reset(self, seed: int | None = 0) -> None:
        self._rng = np.random.default_rng(seed)

    def sample(self, truth: SensorTruth) -> RawSample:
        m = self.models
        z = self._rng.standard_normal(9).tolist()
        fx, fy, mz = m.ft.codes(truth.cuff_fx, truth.cuff_fy, truth.cuff_mz, (z[2], z[3], z[4]))
        frames = {
            "ENCODER": {"EncCount": m.encoder.code(truth.orthosis_angle, z[0])},
            "LOADCELL": {"LcCode": m.loadcell.code(truth.cable_force, z[1])},
            "FT_CUFF": {"FxCode": fx, "FyCode": fy, "MzCode": mz},
            "FSR_RIGHT": {"HeelCode": m.fsr_heel.code(truth.grf_r_heel, z[5]),
                          "ForeCode": m.fsr_fore.code(truth.grf_r_fore, z[6])},
        }
        if m.fsr_left:
            frames["FSR_LEFT"] = {"HeelCode": m.fsr_heel.code(truth.grf_l_heel, z[7]),
                                  "ForeCode": m.fsr_fore.code(truth.grf_l_fore, z[8])}
        return RawSample(frames=frames)
