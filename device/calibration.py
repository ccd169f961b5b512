"""Calibration file schema shared by the device and `calibration/` (INTERFACES.md section 4).

The file is YAML, read with ``yaml.safe_load`` only and validated once here. Every observation
channel maps a measured SI value into the policy observation space as ``obs = scale * si + offset``
(units of the observation: rad, rad/s, BW). A channel that is absent is the identity. The defaults of
every dataclass are the identity calibration, so ``Calibration()`` is a valid "uncalibrated" file.

This module imports only the standard library, numpy-free, plus PyYAML: it runs on the device.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

CALIBRATION_VERSION = 1

# Body weight of the reference model (72 kg, g = 9.81 m/s^2), N. Used until a calibration measures it.
DEFAULT_BODY_WEIGHT_N = 706.3

# Observation names a channel may calibrate (the orthosis observation order of the policy contract).
OBSERVATION_CHANNELS: tuple[str, ...] = (
    "ankle_angle_r",
    "ankle_velocity_r",
    "orthosis_angle",
    "orthosis_velocity",
    "grf_r_vertical",
    "grf_r_horizontal",
    "grf_l_vertical",
    "grf_l_horizontal",
)

_TOP_KEYS = {
    "calibration_version",
    "body_weight_n",
    "channels",
    "fsr",
    "actuator",
    "source_logs",
    "created_utc",
    "generator",
}
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
_FSR_MAX_CODE = 4095


class CalibrationFileError(ValueError):
    """A calibration file that cannot be used; the message names the file, the key and the fix."""


def _finite(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CalibrationFileError(f"{where} must be a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise CalibrationFileError(f"{where} must be finite, got {value!r}")
    return out


def _optional_finite(value: Any, where: str) -> float | None:
    return None if value is None else _finite(value, where)


def _mapping(value: Any, where: str, allowed: set[str]) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise CalibrationFileError(f"{where} must be a mapping, got {type(value).__name__}")
    unknown = sorted(str(k) for k in value if k not in allowed)
    if unknown:
        raise CalibrationFileError(
            f"{where} has unknown key(s) {unknown}; allowed keys are {sorted(allowed)} (check for typos)"
        )
    return value


@dataclass(frozen=True)
class ChannelCalibration:
    """Affine map of one observation channel: ``obs = scale * si + offset``.

    ``r2`` and ``residual`` (RMS, observation units) describe the fit that produced it; None when
    the channel was not fitted from data.
    """

    scale: float = 1.0
    offset: float = 0.0
    r2: float | None = None
    residual: float | None = None

    def __post_init__(self) -> None:
        _finite(self.scale, "channel scale")
        _finite(self.offset, "channel offset")
        if self.scale == 0.0:
            raise CalibrationFileError("channel scale must be non-zero (a zero scale discards the signal)")
        if self.r2 is not None and _finite(self.r2, "channel r2") > 1.0 + 1e-9:
            raise CalibrationFileError(f"channel r2 must be <= 1, got {self.r2}")
        if self.residual is not None and _finite(self.residual, "channel residual") < 0.0:
            raise CalibrationFileError(f"channel residual must be >= 0, got {self.residual}")

    def apply(self, si: float) -> float:
        """Map a measured value (SI or BW) into the observation space."""
        return self.scale * si + self.offset


@dataclass(frozen=True)
class FsrCalibration:
    """FSR ADC codes (0..4095) read with the foot unloaded, subtracted before the FSR inverse law."""

    zero_heel_code: int = 0
    zero_fore_code: int = 0

    def __post_init__(self) -> None:
        for name in ("zero_heel_code", "zero_fore_code"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < _FSR_MAX_CODE:
                raise CalibrationFileError(f"fsr.{name} must be an integer ADC code in 0..4094, got {v!r}")


@dataclass(frozen=True)
class ActuatorCalibration:
    """Pneumatic actuator identified as pure delay + first-order lag from command to cable force (s)."""

    delay_s: float = 0.0
    time_constant_s: float = 0.0
    delay_uncertainty_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("delay_s", "time_constant_s", "delay_uncertainty_s"):
            v = getattr(self, name)
            if v is None and name == "delay_uncertainty_s":
                continue
            if _finite(v, f"actuator.{name}") < 0.0:
                raise CalibrationFileError(f"actuator.{name} must be >= 0 s, got {v}")
            if v > 2.0:
                raise CalibrationFileError(f"actuator.{name} = {v} s is implausible (> 2 s); refit the actuator")


@dataclass(frozen=True)
class SourceLog:
    """A log file the calibration was fitted from, identified by its sha256 (hex, lower case)."""

    path: str
    sha256: str

    def __post_init__(self) -> None:
        if not isinstance(self.path, str) or not self.path:
            raise CalibrationFileError(f"source_logs[].path must be a non-empty string, got {self.path!r}")
        if not isinstance(self.sha256, str) or not _SHA256.match(self.sha256):
            raise CalibrationFileError(
                f"source_logs[].sha256 for {self.path!r} must be 64 lower-case hex digits, got {self.sha256!r}"
            )


@dataclass(frozen=True)
class Calibration:
    """One calibration file. ``Calibration()`` is the identity (uncalibrated) calibration."""

    calibration_version: int = CALIBRATION_VERSION
    body_weight_n: float = DEFAULT_BODY_WEIGHT_N
    channels: dict[str, ChannelCalibration] = field(default_factory=dict)
    fsr: FsrCalibration = field(default_factory=FsrCalibration)
    actuator: ActuatorCalibration = field(default_factory=ActuatorCalibration)
    source_logs: tuple[SourceLog, ...] = ()
    created_utc: str | None = None
    generator: str | None = None

    def __post_init__(self) -> None:
        if self.calibration_version != CALIBRATION_VERSION:
            raise CalibrationFileError(
                f"calibration_version {self.calibration_version!r} is not supported (this device reads "
                f"version {CALIBRATION_VERSION}); regenerate the file with afo-calibrate"
            )
        bw = _finite(self.body_weight_n, "body_weight_n")
        if not 100.0 <= bw <= 3000.0:
            raise CalibrationFileError(
                f"body_weight_n = {bw} N is outside 100..3000 N; it is a weight in newtons, not a mass in kg"
            )
        for name, ch in self.channels.items():
            if name not in OBSERVATION_CHANNELS:
                raise CalibrationFileError(
                    f"channels.{name} is not an observation name; use one of {list(OBSERVATION_CHANNELS)}"
                )
            if not isinstance(ch, ChannelCalibration):
                raise CalibrationFileError(f"channels.{name} must be a ChannelCalibration")

    def channel(self, name: str) -> ChannelCalibration:
        """The calibration of one observation channel (identity when the file does not list it)."""
        if name not in OBSERVATION_CHANNELS:
            raise KeyError(f"{name!r} is not an observation name; use one of {list(OBSERVATION_CHANNELS)}")
        return self.channels.get(name, ChannelCalibration())

    def apply(self, name: str, si: float) -> float:
        """``scale * si + offset`` for observation ``name``."""
        return self.channel(name).apply(si)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form written to YAML (key order as in INTERFACES.md section 4)."""
        out: dict[str, Any] = {
            "calibration_version": self.calibration_version,
            "body_weight_n": float(self.body_weight_n),
            "channels": {},
            "fsr": {"zero_heel_code": self.fsr.zero_heel_code, "zero_fore_code": self.fsr.zero_fore_code},
            "actuator": {
                "delay_s": float(self.actuator.delay_s),
                "time_constant_s": float(self.actuator.time_constant_s),
                "delay_uncertainty_s": (
                    None if self.actuator.delay_uncertainty_s is None else float(self.actuator.delay_uncertainty_s)
                ),
            },
            "source_logs": [{"path": s.path, "sha256": s.sha256} for s in self.source_logs],
        }
        for name, ch in self.channels.items():
            entry: dict[str, Any] = {"scale": float(ch.scale), "offset": float(ch.offset)}
            if ch.r2 is not None:
                entry["r2"] = float(ch.r2)
            if ch.residual is not None:
                entry["residual"] = float(ch.residual)
            out["channels"][name] = entry
        if self.created_utc is not None:
            out["created_utc"] = self.created_utc
        if self.generator is not None:
            out["generator"] = self.generator
        return out


def calibration_from_dict(data: Any, source: str = "<dict>") -> Calibration:
    """Validate plain data (as from ``yaml.safe_load``) and build a Calibration.

    Raises CalibrationFileError naming ``source`` and the offending key.
    """
    try:
        return _from_dict(data)
    except CalibrationFileError as exc:
        raise CalibrationFileError(f"{source}: {exc}") from None


def _from_dict(data: Any) -> Calibration:
    top = _mapping(data, "the calibration file", _TOP_KEYS)
    if "calibration_version" not in top:
        raise CalibrationFileError("missing calibration_version (expected 1); regenerate with afo-calibrate")
    version = top["calibration_version"]
    if isinstance(version, bool) or not isinstance(version, int):
        raise CalibrationFileError(f"calibration_version must be an integer, got {version!r}")

    channels: dict[str, ChannelCalibration] = {}
    raw_channels = top.get("channels") or {}
    if not isinstance(raw_channels, dict):
        raise CalibrationFileError("channels must be a mapping of observation name -> {scale, offset}")
    for name, raw in raw_channels.items():
        where = f"channels.{name}"
        entry = _mapping(raw, where, {"scale", "offset", "r2", "residual"})
        try:
            channels[str(name)] = ChannelCalibration(
                scale=_finite(entry.get("scale", 1.0), f"{where}.scale"),
                offset=_finite(entry.get("offset", 0.0), f"{where}.offset"),
                r2=_optional_finite(entry.get("r2"), f"{where}.r2"),
                residual=_optional_finite(entry.get("residual"), f"{where}.residual"),
            )
        except CalibrationFileError as exc:
            raise CalibrationFileError(f"{where}: {exc}") from None

    raw_fsr = _mapping(top.get("fsr") or {}, "fsr", {"zero_heel_code", "zero_fore_code"})
    fsr = FsrCalibration(
        zero_heel_code=raw_fsr.get("zero_heel_code", 0), zero_fore_code=raw_fsr.get("zero_fore_code", 0)
    )

    raw_act = _mapping(
        top.get("actuator") or {}, "actuator", {"delay_s", "time_constant_s", "delay_uncertainty_s"}
    )
    actuator = ActuatorCalibration(
        delay_s=_finite(raw_act.get("delay_s", 0.0), "actuator.delay_s"),
        time_constant_s=_finite(raw_act.get("time_constant_s", 0.0), "actuator.time_constant_s"),
        delay_uncertainty_s=_optional_finite(raw_act.get("delay_uncertainty_s"), "actuator.delay_uncertainty_s"),
    )

    raw_logs = top.get("source_logs") or []
    if not isinstance(raw_logs, list):
        raise CalibrationFileError("source_logs must be a list of {path, sha256}")
    logs = []
    for i, raw in enumerate(raw_logs):
        entry = _mapping(raw, f"source_logs[{i}]", {"path", "sha256"})
        logs.append(SourceLog(path=entry.get("path", ""), sha256=entry.get("sha256", "")))

    for key in ("created_utc", "generator"):
        if top.get(key) is not None and not isinstance(top[key], str):
            raise CalibrationFileError(f"{key} must be a string, got {top[key]!r}")

    return Calibration(
        calibration_version=version,
        body_weight_n=_finite(top.get("body_weight_n", DEFAULT_BODY_WEIGHT_N), "body_weight_n"),
        channels=channels,
        fsr=fsr,
        actuator=actuator,
        source_logs=tuple(logs),
        created_utc=top.get("created_utc"),
        generator=top.get("generator"),
    )


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate a calibration YAML file.

    Raises CalibrationFileError (never anything else for bad content) with the file name and the fix.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationFileError(
            f"{p}: calibration file not found; run afo-calibrate to create one, or omit it to run uncalibrated"
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationFileError(f"{p}: cannot read calibration file ({exc})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CalibrationFileError(f"{p}: not valid YAML ({exc}); fix the syntax or regenerate it") from None
    if data is None:
        raise CalibrationFileError(f"{p}: calibration file is empty; regenerate it with afo-calibrate")
    return calibration_from_dict(data, source=str(p))


def save_calibration(calibration: Calibration, path: str | Path) -> Path:
    """Write ``calibration`` as YAML (atomically: temp file then rename). Returns the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    text = "# AFO calibration file (INTERFACES.md section 4): obs = scale * si + offset\n"
    text += yaml.safe_dump(calibration.to_dict(), sort_keys=False, default_flow_style=None)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(p)
    return p
