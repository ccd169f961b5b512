"""Sensor models: DBC SI values -> physical SI (INTERFACES.md section 6), and the nominal forward laws.

Pure functions, no state. Inputs are what `device.protocol` decodes (the DBC factor already applied):
``EncCount`` in rad, ``LcCode`` in N (zero code still in), F/T in N and N*m, FSR codes 0..4095.
Each function takes a Python float/int or a numpy array (vectorised, same formula). The forward laws
(`encoder_count`, `loadcell_code`, `fsr_code`) are what a nominal MCU would send for a true quantity.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Optional, TypeVar, Union

import numpy as np

#: Counts per revolution the DBC factor of ``EncCount`` assumes (2*pi/16384 rad per count).
DBC_ENCODER_COUNTS_PER_REV = 16384
#: N per code the DBC factor of ``LcCode`` assumes.
DBC_LOADCELL_N_PER_CODE = 1e-4
#: FSR ADC full scale (12 bit).
FSR_FULL_SCALE = 4095

Num = Union[float, int, np.ndarray]
T = TypeVar("T", float, np.ndarray)


@dataclass(frozen=True)
class SensorModelConfig:
    """Nominal sensor parameters (calibration may replace the zero codes and the FSR half-force).

    encoder_counts_per_rev: counts/rev of the encoder (14 bit: 16384).
    encoder_zero_rad: reading (rad) at the orthosis neutral angle, subtracted.
    encoder_sign: +1, or -1 when the encoder is mounted reversed (plantarflexion must be negative).
    loadcell_n_per_code: load cell sensitivity, N per ADC code.
    loadcell_zero_code: ADC code at zero cable tension.
    ft_bias_fx_n, ft_bias_fy_n, ft_bias_mz_nm: F/T readings at zero load (orthosis cuff frame), subtracted.
    fsr_f_half_n: force at which an FSR reads half scale, N (saturating conductance law).
    fsr_zero_heel_code, fsr_zero_fore_code: unloaded FSR codes, subtracted before the inverse law.
    """

    encoder_counts_per_rev: int = DBC_ENCODER_COUNTS_PER_REV
    encoder_zero_rad: float = 0.0
    encoder_sign: int = 1
    loadcell_n_per_code: float = DBC_LOADCELL_N_PER_CODE
    loadcell_zero_code: int = 0
    ft_bias_fx_n: float = 0.0
    ft_bias_fy_n: float = 0.0
    ft_bias_mz_nm: float = 0.0
    fsr_f_half_n: float = 600.0
    fsr_zero_heel_code: int = 0
    fsr_zero_fore_code: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            is_int = f.type in ("int", int)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or (is_int and not isinstance(v, int)):
                kind = "an integer" if is_int else "a number"
                raise ValueError(f"SensorModelConfig.{f.name} must be {kind}, got {v!r}")
            if not math.isfinite(v):
                raise ValueError(f"SensorModelConfig.{f.name} must be finite, got {v!r}")
        if self.encoder_counts_per_rev <= 0:
            raise ValueError("SensorModelConfig.encoder_counts_per_rev must be > 0 (14-bit encoder: 16384)")
        if self.encoder_sign not in (1, -1):
            raise ValueError(f"SensorModelConfig.encoder_sign must be +1 or -1, got {self.encoder_sign}")
        if self.loadcell_n_per_code <= 0:
            raise ValueError("SensorModelConfig.loadcell_n_per_code must be > 0 (nominal 1e-4 N/code)")
        if self.fsr_f_half_n <= 0:
            raise ValueError("SensorModelConfig.fsr_f_half_n must be > 0 N (nominal 600 N)")
        for name in ("fsr_zero_heel_code", "fsr_zero_fore_code"):
            if not 0 <= getattr(self, name) < FSR_FULL_SCALE:
                raise ValueError(f"SensorModelConfig.{name} must be in 0..{FSR_FULL_SCALE - 1}")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> SensorModelConfig:
        """Build from a dict (e.g. a YAML section); unknown keys are an error naming them."""
        if not isinstance(data, Mapping):
            raise ValueError(f"sensor model config must be a mapping, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown sensor model keys {unknown}; valid keys: {sorted(known)}")
        return cls(**data)


# ----------------------------------------------------------------------------------- encoder
def encoder_angle(enc_rad: T, cfg: SensorModelConfig = SensorModelConfig()) -> T:
    """Orthosis joint angle, rad (plantarflexion negative), from the decoded ``EncCount`` (rad at 16384/rev)."""
    scale = DBC_ENCODER_COUNTS_PER_REV / cfg.encoder_counts_per_rev
    return cfg.encoder_sign * (enc_rad * scale - cfg.encoder_zero_rad)


def encoder_count(angle_rad: Num, counts_per_rev: int = DBC_ENCODER_COUNTS_PER_REV) -> Any:
    """Forward: the count an encoder sends for `angle_rad`, ``round(angle / (2*pi/cpr))`` (int or int array)."""
    c = np.rint(np.asarray(angle_rad, dtype=float) / (2.0 * math.pi / counts_per_rev)).astype(np.int64)
    return int(c) if c.ndim == 0 else c


# --------------------------------------------------------------------------------- load cell
def cable_force(lc_si: T, cfg: SensorModelConfig = SensorModelConfig()) -> T:
    """Cable tension, N, from the decoded ``LcCode`` (code * 1e-4 N): ``(code - zero_code) * N_per_code``."""
    code = lc_si / DBC_LOADCELL_N_PER_CODE
    code = np.rint(code) if isinstance(code, np.ndarray) else round(code)
    return (code - cfg.loadcell_zero_code) * cfg.loadcell_n_per_code


def loadcell_code(force_n: Num, zero_code: int = 0, n_per_code: float = DBC_LOADCELL_N_PER_CODE) -> Any:
    """Forward: ADC code for a cable tension, ``round(F / N_per_code) + zero_code``."""
    c = np.rint(np.asarray(force_n, dtype=float) / n_per_code).astype(np.int64) + zero_code
    return int(c) if c.ndim == 0 else c


# ---------------------------------------------------------------------------------------- F/T
def cuff_wrench(fx: T, fy: T, mz: T, cfg: SensorModelConfig = SensorModelConfig()) -> tuple[T, T, T]:
    """Cuff interaction (Fx N, Fy N, Mz N*m) in the orthosis local frame, zero-load bias removed."""
    return fx - cfg.ft_bias_fx_n, fy - cfg.ft_bias_fy_n, mz - cfg.ft_bias_mz_nm


# ---------------------------------------------------------------------------------------- FSR
def fsr_force(code: T, f_half_n: float = 600.0, zero_code: int = 0) -> T:
    """Force on one FSR channel, N: ``F = F_half * c / (4095 - c)``, ``c = code - zero`` clipped to 0..4094."""
    if isinstance(code, np.ndarray):
        c = np.clip(code.astype(float) - zero_code, 0.0, FSR_FULL_SCALE - 1)
        return f_half_n * c / (FSR_FULL_SCALE - c)
    c = code - zero_code
    if c < 0:
        c = 0
    elif c > FSR_FULL_SCALE - 1:
        c = FSR_FULL_SCALE - 1
    return f_half_n * c / (FSR_FULL_SCALE - c)


def fsr_code(force_n: Num, f_half_n: float = 600.0, zero_code: int = 0) -> Any:
    """Forward: code ``round(4095 * F / (F + F_half)) + zero`` (F < 0 read as 0), clipped to 0..4095."""
    f = np.maximum(np.asarray(force_n, dtype=float), 0.0)
    c = np.clip(np.rint(FSR_FULL_SCALE * f / (f + f_half_n)).astype(np.int64) + zero_code, 0, FSR_FULL_SCALE)
    return int(c) if c.ndim == 0 else c


def foot_grf(heel_n: T, fore_n: T) -> T:
    """Vertical GRF of one foot, N: heel + forefoot."""
    return heel_n + fore_n


def grf_bw(grf_n: T, body_weight_n: float) -> T:
    """GRF in body weights (the policy's unit)."""
    if not body_weight_n > 0:
        raise ValueError(f"body_weight_n must be > 0 N, got {body_weight_n!r}")
    return grf_n / body_weight_n


# ------------------------------------------------------------------------------ whole sample
@dataclass(frozen=True)
class PhysicalSample:
    """Physical SI values of one sensor sample; names match `hil_sim.plant.SensorTruth`.

    Angles rad, forces N (GRF vertical), moment N*m, F/T in the orthosis cuff frame.
    Channels whose frame is absent from the sample are None.
    """

    orthosis_angle: float
    cable_force: Optional[float]
    cuff_fx: Optional[float]
    cuff_fy: Optional[float]
    cuff_mz: Optional[float]
    grf_r_heel: float
    grf_r_fore: float
    grf_r_vertical: float
    grf_l_heel: Optional[float]
    grf_l_fore: Optional[float]
    grf_l_vertical: Optional[float]


def physical_from_frames(
    frames: Mapping[str, Mapping[str, float]], cfg: SensorModelConfig = SensorModelConfig()
) -> PhysicalSample:
    """One assembled sample (frame name -> decoded signals) -> `PhysicalSample`.

    ENCODER and FSR_RIGHT are required; LOADCELL, FT_CUFF and FSR_LEFT are optional.
    """
    missing = [n for n in ("ENCODER", "FSR_RIGHT") if n not in frames]
    if missing:
        raise ValueError(f"sample lacks required frames {missing}; assemble ENCODER and FSR_RIGHT of one sample")
    r = frames["FSR_RIGHT"]
    rh = fsr_force(r["HeelCode"], cfg.fsr_f_half_n, cfg.fsr_zero_heel_code)
    rf = fsr_force(r["ForeCode"], cfg.fsr_f_half_n, cfg.fsr_zero_fore_code)
    lc = frames.get("LOADCELL")
    ft = frames.get("FT_CUFF")
    fx = fy = mz = None
    if ft is not None:
        fx, fy, mz = cuff_wrench(ft["FxCode"], ft["FyCode"], ft["MzCode"], cfg)
    lh = lf = lv = None
    left = frames.get("FSR_LEFT")
    if left is not None:
        lh = fsr_force(left["HeelCode"], cfg.fsr_f_half_n, cfg.fsr_zero_heel_code)
        lf = fsr_force(left["ForeCode"], cfg.fsr_f_half_n, cfg.fsr_zero_fore_code)
        lv = foot_grf(lh, lf)
    return PhysicalSample(
        orthosis_angle=encoder_angle(frames["ENCODER"]["EncCount"], cfg),
        cable_force=None if lc is None else cable_force(lc["LcCode"], cfg),
        cuff_fx=fx,
        cuff_fy=fy,
        cuff_mz=mz,
        grf_r_heel=rh,
        grf_r_fore=rf,
        grf_r_vertical=foot_grf(rh, rf),
        grf_l_heel=lh,
        grf_l_fore=lf,
        grf_l_vertical=lv,
    )
