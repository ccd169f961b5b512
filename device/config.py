"""Typed device configuration, loaded from YAML and validated once at the edge.

`load_config(path)` reads the file with `yaml.safe_load`, checks every field against the dataclasses
below and returns a frozen `DeviceConfig`. Any unknown, missing or invalid field raises `ConfigError`
whose message starts with the dotted field path, e.g.
``safety.max_rate_per_s: must be > 0, got -1``. Relative paths are resolved against the directory of
the config file. Units are SI unless a field name says otherwise (``_hz``, ``_bw``, ``_us``).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union

import yaml

__all__ = [
    "BusConfig",
    "CalibrationRef",
    "ConfigError",
    "DelayConfig",
    "DeviceConfig",
    "LoggingConfig",
    "PolicyRef",
    "PredictiveConfig",
    "RealtimeConfig",
    "SafetyConfig",
    "ScaleShiftConfig",
    "SensorConfig",
    "config_from_dict",
    "load_config",
]

SENSOR_FRAMES = ("ENCODER", "LOADCELL", "FT_CUFF", "FSR_RIGHT", "FSR_LEFT")

#: Quantities `safety.sensor_limits` may bound. Observation names are checked on the observation
#: (rad, rad/s, GRF in body weights BW); the others on the physical SI values (rad, N, N*m).
LIMITABLE_QUANTITIES = (
    "orthosis_angle", "orthosis_velocity", "ankle_angle_r", "ankle_velocity_r",
    "cable_force", "cuff_fx", "cuff_fy", "cuff_mz",
    "grf_r_heel", "grf_r_fore", "grf_l_heel", "grf_l_fore", "grf_r_total", "grf_l_total",
    "grf_r_vertical", "grf_r_horizontal", "grf_l_vertical", "grf_l_horizontal",
)  # fmt: skip


class ConfigError(ValueError):
    """A config field is unknown, missing or invalid. The message starts with the field path."""


def _check(**rules: Any) -> dict[str, Any]:
    """Field metadata: numeric bounds (gt, ge, lt, le) checked after type conversion."""
    return {"check": rules}


@dataclass(frozen=True)
class BusConfig:
    """python-can bus: passed as `can.Bus(interface=, channel=, bitrate=, **kwargs)`."""

    interface: str = "virtual"
    channel: Union[str, int, None] = "afo"
    bitrate: Union[int, None] = None
    kwargs: dict[str, Any] = field(default_factory=dict)

    def bus_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for `can.Bus(**kwargs)`; `None` entries are left out."""
        out: dict[str, Any] = {"interface": self.interface}
        if self.channel is not None:
            out["channel"] = self.channel
        if self.bitrate is not None:
            out["bitrate"] = self.bitrate
        out.update(self.kwargs)
        return out


@dataclass(frozen=True)
class PolicyRef:
    """ONNX policy artifact, the sha256 (hex) it must have (`null` skips the check) and the control
    period (s) it must have been trained at (compared with the artifact's contract, 5 % tolerance).
    The loop evaluates the (memoryless) policy on its own grid at this period and holds the action in
    between (device/loop.py); `rate_hz` must be at least 1 / control_period_s."""

    path: Path = Path("policies/example_orthosis_untrained.onnx")
    sha256: Union[str, None] = None
    control_period_s: float = field(default=0.005, metadata=_check(gt=0, le=0.1))


@dataclass(frozen=True)
class CalibrationRef:
    """Calibration file (INTERFACES.md §4); `path: null` runs on nominal sensor models."""

    path: Union[Path, None] = None


@dataclass(frozen=True)
class SensorConfig:
    """Sensor-model parameters and the observation fill rules (INTERFACES.md §6)."""

    body_weight_n: float = field(default=706.3, metadata=_check(gt=0))
    encoder_zero_rad: float = 0.0
    encoder_sign: Literal[1, -1] = 1
    fsr_f_half_n: float = field(default=600.0, metadata=_check(gt=0))
    loadcell_zero_code: int = 0
    velocity_cutoff_hz: float = field(default=15.0, metadata=_check(gt=0))
    left_grf: Literal["mirror", "zero", "fsr"] = "mirror"
    default_stride_s: float = field(default=1.1, metadata=_check(gt=0.2, le=5.0))
    heel_strike_bw: float = field(default=0.2, metadata=_check(gt=0))
    mcu_rate_hz: Union[float, None] = field(default=None, metadata=_check(gt=0))  # null: estimated
    required_frames: tuple[str, ...] = ("ENCODER", "LOADCELL", "FT_CUFF", "FSR_RIGHT")


@dataclass(frozen=True)
class SafetyConfig:
    """Safety limits. Times in s, rates in activation units per s, limits in SI of each quantity."""

    command_min: float = field(default=0.0, metadata=_check(ge=0.0, le=1.0))
    command_max: float = field(default=1.0, metadata=_check(ge=0.0, le=1.0))
    max_rate_per_s: float = field(default=25.0, metadata=_check(gt=0))
    soft_start_s: float = field(default=0.5, metadata=_check(ge=0))
    fade_out_s: float = field(default=0.3, metadata=_check(ge=0))
    stale_timeout_s: float = field(default=0.02, metadata=_check(gt=0))
    heartbeat_timeout_s: float = field(default=0.05, metadata=_check(gt=0))
    mcu_active_grace_s: float = field(default=0.1, metadata=_check(gt=0))
    e2e_error_budget: int = field(default=5, metadata=_check(ge=0))
    e2e_error_window_s: float = field(default=1.0, metadata=_check(gt=0))
    bus_error_budget: int = field(default=3, metadata=_check(ge=0))
    bus_error_window_s: float = field(default=1.0, metadata=_check(gt=0))
    overrun_burst: int = field(default=5, metadata=_check(ge=1))
    overrun_window_s: float = field(default=0.1, metadata=_check(gt=0))
    sensor_limits: dict[str, tuple[float, float]] = field(
        default_factory=lambda: {
            "orthosis_angle": (-0.9, 0.7),
            "cable_force": (-100.0, 830.0),
            "grf_r_vertical": (-0.1, 3.0),
            "grf_l_vertical": (-0.1, 3.0),
        }
    )
    auto_start: bool = True


@dataclass(frozen=True)
class ScaleShiftConfig:
    """The paper's delay mode: obs' = scale * obs + shift on the angle and vertical-GRF channels."""

    angle_scale: float = field(default=1.0, metadata=_check(gt=0))
    angle_shift_rad: float = 0.0
    grf_scale: float = field(default=1.0, metadata=_check(gt=0))
    grf_shift_bw: float = 0.0


@dataclass(frozen=True)
class PredictiveConfig:
    """Predictive delay mode: estimate the observation tau ahead (tau from calibration unless set)."""

    method: Literal["phase", "poly"] = "phase"
    tau_s: Union[float, None] = field(default=None, metadata=_check(ge=0, le=0.5))
    template_bins: int = field(default=100, metadata=_check(ge=10, le=1000))
    template_alpha: float = field(default=0.5, metadata=_check(gt=0, le=1))
    poly_window_s: float = field(default=0.04, metadata=_check(gt=0, le=1.0))
    poly_order: int = field(default=2, metadata=_check(ge=1, le=4))


@dataclass(frozen=True)
class DelayConfig:
    """Actuator-delay compensation: `scale_shift` (paper), `predictive`, or `none`."""

    mode: Literal["scale_shift", "predictive", "none"] = "scale_shift"
    scale_shift: ScaleShiftConfig = field(default_factory=ScaleShiftConfig)
    predictive: PredictiveConfig = field(default_factory=PredictiveConfig)


@dataclass(frozen=True)
class RealtimeConfig:
    """Optional OS real-time measures, each applied only when permitted (a message says when not)."""

    sched_fifo_priority: int = field(default=0, metadata=_check(ge=0, le=99))
    cpu_affinity: tuple[int, ...] = ()
    mlockall: bool = False
    gc_freeze: bool = True
    spin_us: float = field(default=300.0, metadata=_check(ge=0, le=10000))
    switch_interval_us: float = field(default=200.0, metadata=_check(gt=0, le=100000))
    max_frames_per_cycle: int = field(default=256, metadata=_check(ge=1, le=4096))
    gc_manual: bool = True  # run(): no automatic GC; young generations collected in the slack after a step
    # spin with dry runs of the hot path (Controller.dry_run) instead of idly: with spin_us 1000 the step
    # ran 15-25 % faster on the shared VM, with 300 no faster (A/B in BENCHMARKS.md `controller`); off by
    # default: a long spin costs half a core at 500 Hz and shortens the log writer's window
    warm_spin: bool = False
    # in the spin before a period that will evaluate the policy, one ONNX Runtime call on the current
    # policy input (no effect on what is sent: the step's own call overwrites input and output), so the
    # step's call finds the session's code and data warm: the call in the step fell from 83-320 to
    # 30-49 us in the paced loop (A/B in BENCHMARKS.md `controller`, round 4); ignored with warm_spin
    warm_policy: bool = True


@dataclass(frozen=True)
class LoggingConfig:
    """MCAP logging: one file per run under `dir`."""

    enabled: bool = True
    dir: Path = Path("../out/device_logs")


@dataclass(frozen=True)
class DeviceConfig:
    """The whole device configuration."""

    config_version: int = 1
    rate_hz: float = field(default=500.0, metadata=_check(ge=10, le=5000))
    bus: BusConfig = field(default_factory=BusConfig)
    policy: PolicyRef = field(default_factory=PolicyRef)
    calibration: CalibrationRef = field(default_factory=CalibrationRef)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    delay: DelayConfig = field(default_factory=DelayConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)

    @property
    def period_ns(self) -> int:
        """Control period in ns."""
        return int(round(1e9 / self.rate_hz))


# ---------------------------------------------------------------------------------------------------
# Generic, strict conversion from the YAML tree to the dataclasses above.


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(value: Any, tp: Any, where: str, base: Path) -> Any:
    """Convert a YAML value to type `tp`, raising ConfigError naming `where`."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where, base)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{where}: invalid value {value!r}")
    if origin is Literal:
        if value not in args:
            choices = "|".join(str(a) for a in args)
            raise ConfigError(f"{where}: must be one of {choices}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, where, base)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]", base) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: must be a list of {len(args)} values, got {value!r}")
        return tuple(_convert(v, a, f"{where}[{i}]", base) for i, (v, a) in enumerate(zip(value, args)))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: must be a mapping, got {value!r}")
        kt, vt = args
        return {
            _convert(k, kt, f"{where}", base): _convert(v, vt, f"{where}.{k}", base) for k, v in value.items()
        }
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: must be a number, got {value!r}")
        try:
            f = float(value)
        except OverflowError:  # an integer beyond the float range
            raise ConfigError(f"{where}: must be finite, got an integer of {len(str(abs(value)))} digits") from None
        if not math.isfinite(f):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
        return f
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: must be a string, got {value!r}")
        return value
    if tp is Path:
        if not isinstance(value, str) or not value or "\x00" in value:
            raise ConfigError(f"{where}: must be a path string (no NUL), got {value!r}")
        p = Path(value).expanduser()
        return p if p.is_absolute() else (base / p).resolve()
    raise ConfigError(f"{where}: unsupported type {_type_name(tp)}")  # pragma: no cover


def _check_bounds(value: Any, rules: dict[str, Any], where: str) -> None:
    if value is None:
        return
    ops = {
        "gt": (lambda v, b: v > b, ">"),
        "ge": (lambda v, b: v >= b, ">="),
        "lt": (lambda v, b: v < b, "<"),
        "le": (lambda v, b: v <= b, "<="),
    }
    for key, bound in rules.items():
        ok, sym = ops[key]
        if not ok(value, bound):
            shown = f"{value:g}" if isinstance(value, float) else (str(value) if abs(value) < 10**15 else f"an integer of {len(str(abs(value)))} digits")
            raise ConfigError(f"{where}: must be {sym} {bound:g}, got {shown}")


def _build(cls: type, data: Any, where: str, base: Path) -> Any:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'}: must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    prefix = f"{where}." if where else ""
    for key in data:
        if key not in fields:
            known = ", ".join(fields)
            raise ConfigError(f"{prefix}{key}: unknown field (known: {known})")
    kwargs = {}
    for name, f in fields.items():
        path = f"{prefix}{name}"
        if name not in data:
            if dataclasses.is_dataclass(hints[name]):
                kwargs[name] = _build(hints[name], {}, path, base)
            continue
        value = _convert(data[name], hints[name], path, base)
        _check_bounds(value, f.metadata.get("check", {}), path)
        kwargs[name] = value
    obj = cls(**kwargs)
    if cls is PolicyRef and "path" not in data:
        obj = dataclasses.replace(obj, path=(base / obj.path).resolve())
    if cls is LoggingConfig and "dir" not in data:
        obj = dataclasses.replace(obj, dir=(base / obj.dir).resolve())
    return obj


def _validate(cfg: DeviceConfig) -> None:
    """Cross-field rules that the per-field checks cannot express."""
    s = cfg.safety
    if s.command_min > s.command_max:
        raise ConfigError(
            f"safety.command_min: must be <= safety.command_max ({s.command_max:g}), got {s.command_min:g}"
        )
    for name, (lo, hi) in s.sensor_limits.items():
        if name not in LIMITABLE_QUANTITIES:
            raise ConfigError(
                f"safety.sensor_limits.{name}: unknown quantity (known: {', '.join(LIMITABLE_QUANTITIES)})"
            )
        if lo >= hi:
            raise ConfigError(f"safety.sensor_limits.{name}: low must be < high, got [{lo:g}, {hi:g}]")
    for i, frame in enumerate(cfg.sensors.required_frames):
        if frame not in SENSOR_FRAMES:
            raise ConfigError(
                f"sensors.required_frames[{i}]: must be one of {'|'.join(SENSOR_FRAMES)}, got {frame!r}"
            )
    if "ENCODER" not in cfg.sensors.required_frames or "FSR_RIGHT" not in cfg.sensors.required_frames:
        raise ConfigError("sensors.required_frames: must include ENCODER and FSR_RIGHT (the policy needs both)")
    if cfg.sensors.left_grf == "fsr" and "FSR_LEFT" not in cfg.sensors.required_frames:
        raise ConfigError("sensors.left_grf: 'fsr' needs FSR_LEFT in sensors.required_frames")
    if cfg.policy.sha256 is not None:
        h = cfg.policy.sha256.lower()
        if len(h) != 64 or any(c not in "0123456789abcdef" for c in h):
            raise ConfigError(f"policy.sha256: must be 64 hex digits, got {cfg.policy.sha256!r}")
    if cfg.config_version != 1:
        raise ConfigError(f"config_version: this device reads version 1, got {cfg.config_version}")
    policy_hz = 1.0 / cfg.policy.control_period_s
    if cfg.rate_hz < policy_hz * (1.0 - 0.05):
        raise ConfigError(
            f"rate_hz: must be >= the policy rate 1 / policy.control_period_s = {policy_hz:g} Hz (the loop "
            f"cannot evaluate the policy faster than it runs), got {cfg.rate_hz:g}"
        )
    min_spin_period_us = 1e6 / cfg.rate_hz
    if cfg.realtime.spin_us >= min_spin_period_us:
        raise ConfigError(
            f"realtime.spin_us: must be < the control period ({min_spin_period_us:g} us), "
            f"got {cfg.realtime.spin_us:g}"
        )


def config_from_dict(data: Any, base_dir: Union[str, Path] = ".") -> DeviceConfig:
    """Build and validate a `DeviceConfig` from a parsed YAML tree; paths relative to `base_dir`."""
    cfg = _build(DeviceConfig, data, "", Path(base_dir).resolve())
    _validate(cfg)
    return cfg


def load_config(path: Union[str, Path]) -> DeviceConfig:
    """Read, validate and return the device config at `path` (YAML, `yaml.safe_load`)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config file ({exc.strerror}); pass an existing YAML file") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text ({exc.reason} at byte {exc.start}); save the config as UTF-8") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML ({exc}); fix the syntax") from exc
    return config_from_dict(data, p.parent)
