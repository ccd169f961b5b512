"""Device config: the shipped default loads; every kind of bad field is named in a ConfigError."""

from __future__ import annotations

from pathlib import Path

import pytest

from device.config import ConfigError, DeviceConfig, config_from_dict, load_config

DEFAULT = Path(__file__).resolve().parents[1] / "device" / "default_config.yaml"


def test_default_config_loads_and_paths_are_relative_to_it():
    cfg = load_config(DEFAULT)
    assert isinstance(cfg, DeviceConfig)
    assert cfg.rate_hz == 500 and cfg.period_ns == 2_000_000
    assert cfg.policy.path.parent == DEFAULT.parent / "policies"     # relative to the config file
    assert cfg.policy.path.is_file()
    assert cfg.logging.dir == (DEFAULT.parent / ".." / "out" / "device_logs").resolve()
    assert cfg.bus.bus_kwargs() == {"interface": "virtual", "channel": "afo"}
    assert cfg.delay.mode == "scale_shift"


def test_bus_kwargs_are_passed_through(tmp_path):
    cfg = config_from_dict(
        {"bus": {"interface": "remote", "channel": "ws://127.0.0.1:54701/", "bitrate": 500000,
                 "kwargs": {"receive_own_messages": False}}}, tmp_path)
    assert cfg.bus.bus_kwargs() == {"interface": "remote", "channel": "ws://127.0.0.1:54701/",
                                    "bitrate": 500000, "receive_own_messages": False}


@pytest.mark.parametrize(
    "data, message",
    [
        ({"safety": {"max_rate_per_s": -1}}, "safety.max_rate_per_s: must be > 0, got -1"),
        ({"rate_hz": 0}, "rate_hz: must be >= 10, got 0"),
        ({"rate_hz": "fast"}, "rate_hz: must be a number, got 'fast'"),
        ({"rate_hz": True}, "rate_hz: must be a number"),
        ({"rate_hz": 100}, "rate_hz: must be >= the policy rate 1 / policy.control_period_s = 200 Hz"),
        ({"rate_hz": 400, "policy": {"control_period_s": 0.002}}, "rate_hz: must be >= the policy rate"),
        ({"policy": {"control_period_s": 0}}, "policy.control_period_s: must be > 0"),
        ({"bogus": 1}, "bogus: unknown field"),
        ({"safety": {"max_rate": 3}}, "safety.max_rate: unknown field"),
        ({"delay": {"mode": "magic"}}, "delay.mode: must be one of scale_shift|predictive|none, got 'magic'"),
        ({"delay": {"predictive": {"method": "oracle"}}}, "delay.predictive.method: must be one of phase|poly"),
        ({"delay": {"predictive": {"tau_s": -0.1}}}, "delay.predictive.tau_s: must be >= 0"),
        ({"sensors": {"left_grf": "guess"}}, "sensors.left_grf: must be one of mirror|zero|fsr"),
        ({"sensors": {"required_frames": ["ENCODER", "GYRO"]}}, "sensors.required_frames[1]: must be one of"),
        ({"sensors": {"required_frames": ["ENCODER"]}}, "sensors.required_frames: must include ENCODER and FSR_RIGHT"),
        ({"sensors": {"left_grf": "fsr"}}, "sensors.left_grf: 'fsr' needs FSR_LEFT"),
        ({"realtime": {"cpu_affinity": [0, "one"]}}, "realtime.cpu_affinity[1]: must be an integer"),
        ({"realtime": {"sched_fifo_priority": 120}}, "realtime.sched_fifo_priority: must be <= 99"),
        ({"rate_hz": 1000, "realtime": {"spin_us": 1500}}, "realtime.spin_us: must be < the control period"),
        ({"safety": {"command_min": 0.5, "command_max": 0.2}}, "safety.command_min: must be <= safety.command_max"),
        ({"safety": {"sensor_limits": {"orthosis_angle": [1, -1]}}}, "safety.sensor_limits.orthosis_angle: low must be < high"),
        ({"safety": {"sensor_limits": {"knee": [0, 1]}}}, "safety.sensor_limits.knee: unknown quantity"),
        ({"safety": {"sensor_limits": {"cable_force": [0]}}}, "safety.sensor_limits.cable_force: must be a list of 2"),
        ({"safety": {"stale_timeout_s": float("nan")}}, "safety.stale_timeout_s: must be finite"),
        ({"policy": {"sha256": "abc"}}, "policy.sha256: must be 64 hex digits"),
        ({"policy": {"path": 3}}, "policy.path: must be a path string"),
        ({"bus": {"kwargs": [1]}}, "bus.kwargs: must be a mapping"),
        ({"bus": "can0"}, "bus: must be a mapping"),
        ({"config_version": 2}, "config_version: this device reads version 1"),
        ([1, 2], "config: must be a mapping"),
    ],
)
def test_invalid_fields_are_named(tmp_path, data, message):
    with pytest.raises(ConfigError) as exc:
        config_from_dict(data, tmp_path)
    assert message in str(exc.value)


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("rate_hz: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    evil = tmp_path / "evil.yaml"
    evil.write_text("rate_hz: !!python/object/apply:os.system ['echo pwned']\n")
    with pytest.raises(ConfigError, match="not valid YAML"):  # safe_load refuses python tags
        load_config(evil)


def test_relative_paths_resolve_against_the_config_file(tmp_path):
    sub = tmp_path / "cfg"
    sub.mkdir()
    f = sub / "device.yaml"
    f.write_text("policy: {path: ../p/policy.onnx}\ncalibration: {path: cal.yaml}\nlogging: {dir: logs}\n")
    cfg = load_config(f)
    assert cfg.policy.path == tmp_path / "p" / "policy.onnx"
    assert cfg.calibration.path == sub / "cal.yaml"
    assert cfg.logging.dir == sub / "logs"


def test_config_is_frozen(tmp_path):
    cfg = config_from_dict({}, tmp_path)
    with pytest.raises(AttributeError):
        cfg.rate_hz = 1000  # type: ignore[misc]
