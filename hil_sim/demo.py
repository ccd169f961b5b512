"""`afo-hil demo`: the real device controller against the HIL simulator over CAN.

One assisted pass (the device's MCAP log goes to DIR/run.mcap) and, for the baseline, one unassisted
pass (same everything, the MCU never drives the actuator). Writes DIR/summary.json and gait-cycle
plots DIR/*.png. The device runs its unchanged code path (`device.loop.build_controller` on the
shipped `device/default_config.yaml`); only the bus (and, with --policy, the policy path) is overridden.

Lockstep (default) is deterministic: the device's clock is the simulation clock. Real time runs the
MCU on wall-clock deadlines in a thread and the controller's own paced `run()` in another.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from hil_sim.faults import FaultInjector, FaultSpec, load_fault_script
from hil_sim.mcu import McuConfig, McuEmulator
from hil_sim.pacing import Lockstep, RealtimeMcu, SimClock
from hil_sim.plant import (
    PATH_POINT_MODES,
    ActuatorParams,
    GaitTable,
    PlaybackParams,
    ReferencePlaybackPlant,
    load_gait_table,
)
from hil_sim.sensor_models import SensorModels, SensorSuite
from hil_sim.transport import RemoteCanServer, TransportConfig, device_bus_dict, open_bus

PACKAGE_DIR = Path(__file__).resolve().parent
REPO_DIR = PACKAGE_DIR.parent
DEFAULT_HIL_CONFIG = PACKAGE_DIR / "default_hil.yaml"
DEVICE_DIR = REPO_DIR / "device"
DEFAULT_DEVICE_CONFIG = DEVICE_DIR / "default_config.yaml"
UNTRAINED_POLICY = DEVICE_DIR / "policies" / "example_orthosis_untrained.onnx"


class DemoError(RuntimeError):
    """The demo cannot run; the message says what to fix."""


def say(msg: str) -> None:
    print(f"afo-hil: {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- HIL configuration
@dataclass(frozen=True)
class HilConfig:
    """The simulator's configuration (`hil_sim/default_hil.yaml`), validated once."""

    seed: int = 0
    mcu: McuConfig = field(default_factory=McuConfig)
    plant_kind: str = "auto"
    plant_driver: str = "ankle_muscle"   # MuJoCo plant human driver: spring | ankle_muscle (hil_sim.hybrid_driver)
    plant_path_points: str = "kinematic"  # MuJoCo plant moving muscle path points: kinematic | joints (PATH_POINT_MODES)
    playback: PlaybackParams = field(default_factory=PlaybackParams)
    sensors: SensorModels = field(default_factory=SensorModels)
    bus: TransportConfig = field(default_factory=TransportConfig)
    auto_reset_s: float = 0.3
    unassisted_baseline: bool = True


def _section(doc: dict, key: str, allowed: set[str] | None = None) -> dict:
    v = doc.get(key) or {}
    if not isinstance(v, dict):
        raise DemoError(f"HIL config: '{key}' must be a mapping, got {v!r}")
    if allowed is not None and set(v) - allowed:
        raise DemoError(f"HIL config: {key}: unknown key(s) {sorted(set(v) - allowed)}; allowed {sorted(allowed)}")
    return v


def _dataclass_from(cls, values: dict, where: str, **extra):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - names
    if unknown:
        raise DemoError(f"HIL config: {where}: unknown parameter(s) {sorted(unknown)}; valid: {sorted(names)}")
    try:
        return cls(**values, **extra)
    except (TypeError, ValueError) as exc:
        raise DemoError(f"HIL config: {where}: {exc}") from None


def hil_config_from_dict(doc: Any) -> HilConfig:
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise DemoError("HIL config must be a YAML mapping")
    top = {"hil_version", "seed", "mcu", "plant", "sensors", "bus", "demo"}
    if set(doc) - top:
        raise DemoError(f"HIL config: unknown top-level key(s) {sorted(set(doc) - top)}; allowed {sorted(top)}")
    if doc.get("hil_version", 1) != 1:
        raise DemoError(f"HIL config: hil_version {doc.get('hil_version')!r} unsupported; this simulator reads 1")
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise DemoError(f"HIL config: seed must be an integer, got {seed!r}")
    plant = _section(doc, "plant", {"kind", "driver", "path_points", "playback", "actuator"})
    kind = plant.get("kind", "auto")
    if kind not in ("auto", "mujoco", "playback"):
        raise DemoError(f"HIL config: plant.kind must be auto|mujoco|playback, got {kind!r}")
    plant_driver = plant.get("driver", HilConfig.plant_driver)
    if plant_driver not in PLANT_DRIVERS:
        raise DemoError(f"HIL config: plant.driver must be {'|'.join(PLANT_DRIVERS)}, got {plant_driver!r}")
    path_points = plant.get("path_points", HilConfig.plant_path_points)
    if path_points not in PATH_POINT_MODES:
        raise DemoError(f"HIL config: plant.path_points must be {'|'.join(PATH_POINT_MODES)} (kinematic: OpenSim's "
                        f"moving path points, hil_sim.path_points; joints: the conversion's slide joints), "
                        f"got {path_points!r}")
    actuator = _dataclass_from(ActuatorParams, _section(plant, "actuator"), "plant.actuator")
    playback = _dataclass_from(PlaybackParams, _section(plant, "playback"), "plant.playback", actuator=actuator)
    demo = _section(doc, "demo", {"auto_reset_s", "unassisted_baseline"})
    try:
        sensors = SensorModels.from_dict(_section(doc, "sensors"))
        bus = TransportConfig.from_dict(_section(doc, "bus"))
    except ValueError as exc:
        raise DemoError(f"HIL config: {exc}") from None
    return HilConfig(seed=seed, mcu=_dataclass_from(McuConfig, _section(doc, "mcu"), "mcu"), plant_kind=kind,
                     plant_driver=plant_driver, plant_path_points=path_points, playback=playback, sensors=sensors, bus=bus,
                     auto_reset_s=float(demo.get("auto_reset_s", 0.3)),
                     unassisted_baseline=bool(demo.get("unassisted_baseline", True)))


def load_hil_config(path: str | Path | None = None) -> HilConfig:
    p = Path(path) if path else DEFAULT_HIL_CONFIG
    try:
        doc = yaml.safe_load(p.read_text())
    except OSError as exc:
        raise DemoError(f"cannot read HIL config {p}: {exc.strerror}; pass --hil-config with an existing file") from None
    except UnicodeDecodeError as exc:
        raise DemoError(f"HIL config {p} is not UTF-8 text (byte {exc.start}); save it as UTF-8 YAML") from None
    except yaml.YAMLError as exc:
        raise DemoError(f"HIL config {p} is not valid YAML: {exc}") from None
    return hil_config_from_dict(doc)


# ----------------------------------------------------------------------------- plant + policy choice
def choose_plant_kind(kind: str, hil: HilConfig, severity_pct: float, seed: int) -> str:
    """Resolve `auto`: `mujoco` if the MuJoCo plant stands the walking probe, else `playback` (said so)."""
    if kind == "playback":
        return kind
    try:
        from hil_sim.physics_plant import MujocoPlant  # the physics owner's plant

        problem = probe_plant(_construct_mujoco(MujocoPlant, severity_pct, hil), seed)
    except Exception as exc:   # noqa: BLE001 - any failure: say why
        if kind == "mujoco":
            raise DemoError(f"--plant mujoco: the MuJoCo plant is not usable ({type(exc).__name__}: {exc}); "
                            "use --plant playback") from exc
        problem = f"{type(exc).__name__}: {str(exc)[:160]}"
    if problem is None:
        return "mujoco"
    if kind == "mujoco":
        say(f"warning: the MuJoCo plant fails the walking probe ({problem}); running it as asked")
        return "mujoco"
    say(f"notice: MuJoCo plant not usable for walking yet ({problem}); falling back to the kinematic "
        "playback plant")
    return "playback"


def make_plant(kind: str, hil: HilConfig, severity_pct: float, seed: int):
    """(plant, name) for kind `mujoco` or `playback` (`auto` is resolved by `choose_plant_kind`)."""
    if kind == "auto":
        kind = choose_plant_kind(kind, hil, severity_pct, seed)
    if kind == "mujoco":
        from hil_sim.physics_plant import MujocoPlant

        plant = _construct_mujoco(MujocoPlant, severity_pct, hil)
    else:
        plant = ReferencePlaybackPlant(dataclasses.replace(hil.playback, severity_pct=severity_pct))
    plant.reset(seed)
    return plant, kind


def probe_plant(plant, seed: int, probe_s: float = 1.0) -> str | None:
    """None if the plant walks `probe_s` seconds unassisted without falling or blowing up, else why."""
    plant.reset(seed)
    plant.set_actuator_command(0.0)
    n = max(1, int(round(0.05 / plant.dt)))
    while plant.time < probe_s:
        plant.step(n)
        tr = plant.truth()
        vals = (tr.ankle_angle_r, tr.orthosis_angle, tr.grf_r[1], tr.grf_l[1], tr.cuff_fx)
        if tr.fallen:
            return f"fell at t={tr.time:.2f} s"
        if not all(math.isfinite(v) for v in vals) or abs(tr.ankle_angle_r) > 1.5:
            return f"unstable state at t={tr.time:.2f} s"
    return None


#: human drivers of the MuJoCo plant (`plant.driver` in the HIL config)
PLANT_DRIVERS = ("spring", "ankle_muscle")


def _construct_mujoco(cls, severity_pct: float, hil: HilConfig):
    """The MuJoCo plant at `severity_pct` (% right soleus weakness) with the config's path points and driver."""
    plant = cls(soleus_weakness_pct=severity_pct, path_points=hil.plant_path_points)
    if hil.plant_driver == "ankle_muscle":
        # springs on pelvis/hips/knees/left ankle, the right ankle by its own (weakened) Hill muscles
        from hil_sim.hybrid_driver import use_hybrid_driver

        use_hybrid_driver(plant)
    return plant


def resolve_policy(explicit: str | None, cfg) -> tuple[Path | None, str]:
    """(policy path or None for the built-in rule policy, description printed to the user)."""
    if explicit:
        p = Path(explicit)
        if not p.is_file():
            raise DemoError(f"--policy {p}: no such file; pass an exported .onnx policy")
        return p.resolve(), f"{p} (from --policy)"
    if cfg is not None and Path(cfg.policy.path).is_file():
        p = Path(cfg.policy.path)
        untrained = p.resolve() == UNTRAINED_POLICY.resolve() or "untrained" in p.name
        kind = "UNTRAINED example named by the device config" if untrained else "shipped, from the device config"
        return p, f"{p} ({kind})"
    if UNTRAINED_POLICY.is_file():
        return UNTRAINED_POLICY, f"{UNTRAINED_POLICY} (UNTRAINED example: no trained policy is shipped yet)"
    return None, "built-in rule policy (no ONNX policy found; the paper's angle/GRF rule)"


class RulePolicy:
    """Fallback when no ONNX artifact exists: the mapping the paper reports for its moderate policy.

    High action when the ankle angle is >= 0.13 rad with vertical GRF >= 0.6 BW (push-off), or >= 0 rad
    in swing (GRF < 0.1 BW). Observation order of INTERFACES.md §3.
    """

    def run(self, obs):
        ankle, grf = float(obs[0]), float(obs[4])
        high = (ankle >= 0.13 and grf >= 0.6) or (ankle >= 0.0 and grf < 0.1)
        return np.array([0.9 if high else 0.0], dtype=np.float32)


# ----------------------------------------------------------------------------- device construction
def load_device_config(bus_dict: dict, policy_path: Path | None, log_dir: Path,
                       calibration_path: Path | None = None):
    """The shipped device config with only the bus (and an explicit policy / calibration file) overridden."""
    from device.config import config_from_dict, load_config

    if DEFAULT_DEVICE_CONFIG.is_file():
        cfg = load_config(DEFAULT_DEVICE_CONFIG)
    else:
        say(f"notice: {DEFAULT_DEVICE_CONFIG} not found; using the device's built-in defaults")
        cfg = config_from_dict({}, DEVICE_DIR)
    from device.config import BusConfig

    bus = BusConfig(interface=bus_dict["interface"], channel=bus_dict["channel"],
                    bitrate=bus_dict.get("bitrate"), kwargs=bus_dict.get("kwargs", {}))
    cfg = dataclasses.replace(cfg, bus=bus, logging=dataclasses.replace(cfg.logging, dir=log_dir))
    if policy_path is not None and Path(cfg.policy.path) != policy_path:
        cfg = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, path=policy_path, sha256=None))
    if calibration_path is not None:
        cfg = dataclasses.replace(cfg, calibration=dataclasses.replace(cfg.calibration, path=Path(calibration_path)))
    return cfg


def check_calibration_file(path: str | Path) -> Path:
    """The calibration file as the device will load it, or DemoError naming the problem."""
    from device.calibration import CalibrationFileError, load_calibration

    p = Path(path)
    if not p.is_file():
        raise DemoError(f"--calibration {p}: no such file; write one with `afo-calibrate LOG.mcap -o {p.name}`")
    try:
        load_calibration(p)
    except CalibrationFileError as exc:
        raise DemoError(f"--calibration {p}: {exc}") from exc
    return p.resolve()


#: observation channels compared with the simulator's truth (`observation_error`), with their units
TRUTH_CHANNELS = {"orthosis_angle": "rad", "grf_r_vertical": "BW"}


def read_observations(log_path: Path, t0_ns: int = 0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The device's ``/observation`` topic of an MCAP log: times (s since ``t0_ns`` on the device clock)
    and the values per observation name (null -> NaN). Empty arrays and {} when there is none."""
    from device.logging.reader import read_log

    ts, rows, names = [], [], None
    for _topic, _t, m in read_log(log_path, topics={"/observation"}):
        names = names or list(m["names"])
        ts.append((m["t_mono"] - t0_ns) * 1e-9)
        rows.append([np.nan if v is None else v for v in m["values"]])
    if not rows:
        return np.zeros(0), {}
    vals = np.asarray(rows, dtype=float)
    return np.asarray(ts), {n: vals[:, i] for i, n in enumerate(names)}


def observation_error(log_path: Path, trace: dict[str, np.ndarray], t0_ns: int, settle_s: float = 1.0) -> dict:
    """RMS error of the device's logged observations against the simulator's truth at the same instant.

    Reads the device's ``/observation`` topic of ``log_path`` (times ``t_mono`` in ns, ``t0_ns`` = sim time
    0) and compares ``orthosis_angle`` (rad; truth: the orthosis joint) and ``grf_r_vertical`` (BW; truth:
    the right foot's vertical GRF over body weight), after ``settle_s`` of walking. Calibration errors of
    the encoder and the insole show here; the filtered velocities and the derived channels are left out.
    Returns {channel: rms, ..., "samples": n}; an empty dict when the log has no observations.
    """
    t, obs_by_name = read_observations(log_path, t0_ns)
    if not obs_by_name or trace["t"].size < 2:
        return {}
    keep = (t > settle_s) & (t <= trace["t"][-1])
    truth = {"orthosis_angle": trace["orthosis_angle"], "grf_r_vertical": trace["grf_r_v"] / trace["body_weight"]}
    out: dict = {}
    for name in TRUTH_CHANNELS:
        if name not in obs_by_name:
            continue
        obs = obs_by_name[name][keep]
        ref = np.interp(t[keep], trace["t"], truth[name])
        out[name] = float(np.sqrt(np.nanmean((obs - ref) ** 2))) if obs.size else float("nan")
    out["samples"] = int(keep.sum())
    return out


class JsonMcapLogger:
    """Minimal MCAP writer (JSON messages, one channel per topic), used only when `device.logging`
    is not available. Same `log(topic, t_ns, message)` / `counts()` / `close()` surface."""

    def __init__(self, path: Path):
        from mcap.writer import Writer

        self._fh = open(path, "wb")   # noqa: SIM115 - closed in close()
        self._w = Writer(self._fh)
        self._w.start(profile="", library="afo-hil fallback logger")
        self._schema = self._w.register_schema("json", "jsonschema", b'{"type": "object"}')
        self._channels: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        self._seq = 0

    def log(self, topic: str, t_ns: int, message: dict) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._w.register_channel(topic, "json", self._schema)
        data = json.dumps(message, separators=(",", ":"), default=float).encode()
        self._w.add_message(ch, log_time=int(t_ns), publish_time=int(t_ns), data=data, sequence=self._seq)
        self._seq += 1
        self._counts[topic] = self._counts.get(topic, 0) + 1

    def counts(self) -> dict[str, int]:
        return dict(self._counts)

    def close(self) -> None:
        self._w.finish()
        self._fh.close()


def open_device_logger(path: Path):
    try:
        from device.logging import open_run_logger
    except ImportError:
        say("notice: device.logging not available; writing the device log with the HIL's minimal MCAP writer")
        return JsonMcapLogger(path)
    return open_run_logger(path)


# ----------------------------------------------------------------------------- trace + metrics
class Trace:
    """Per-MCU-sample truth for metrics and plots (SI)."""

    COLUMNS = ("t", "phase", "ankle", "ankle_ref", "assist_torque", "cable_force", "cuff_fx", "cuff_fy",
               "grf_r_v", "body_weight", "command", "orthosis_angle")

    def __init__(self, table: GaitTable, mcu: McuEmulator):
        self.table = table
        self.mcu = mcu
        self.rows: list[tuple[float, ...]] = []
        self._grid = np.linspace(0.0, 1.0, table.ankle.size).tolist()
        self._ref = table.ankle.tolist()
        self._n = table.ankle.size - 1

    def __call__(self, t: float, truth) -> None:
        x = truth.gait_phase * self._n
        i = min(int(x), self._n - 1)
        ref = self._ref[i] + (x - i) * (self._ref[i + 1] - self._ref[i])
        self.rows.append((t, truth.gait_phase, truth.ankle_angle_r, ref, truth.assist_torque, truth.cable_force,
                          truth.cuff_fx, truth.cuff_fy, truth.grf_r[1], truth.body_weight,
                          self.mcu.command if self.mcu.valve else 0.0, truth.orthosis_angle))

    def array(self) -> dict[str, np.ndarray]:
        a = np.asarray(self.rows, dtype=float).reshape(-1, len(self.COLUMNS))
        return {c: a[:, i] for i, c in enumerate(self.COLUMNS)}


def rmse_deg(tr: dict[str, np.ndarray]) -> float:
    if tr["t"].size == 0:
        return float("nan")
    return float(np.degrees(np.sqrt(np.mean((tr["ankle"] - tr["ankle_ref"]) ** 2))))


def peak_phri_bw(tr: dict[str, np.ndarray]) -> float:
    if tr["t"].size == 0:
        return float("nan")
    return float(np.max(np.hypot(tr["cuff_fx"], tr["cuff_fy"]) / tr["body_weight"]))


def latency_stats_us(lat_ns: list[int]) -> dict[str, float | int | None]:
    if not lat_ns:
        return {"n": 0, "p50": None, "p99": None, "p999": None, "max": None}
    a = np.asarray(lat_ns, dtype=float) * 1e-3
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "p999": float(np.percentile(a, 99.9)), "max": float(a.max())}


def count_mcap(path: Path) -> dict[str, int]:
    """Messages per topic in an MCAP file, read back with the mcap library."""
    from mcap.reader import make_reader

    counts: dict[str, int] = {}
    with open(path, "rb") as fh:
        for _schema, channel, _msg in make_reader(fh).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


# ----------------------------------------------------------------------------- one pass
@dataclass
class PassResult:
    name: str
    trace: dict[str, np.ndarray]
    mcu: McuEmulator
    device_summary: dict
    faults: list[dict]
    transitions: list[dict]
    wall_s: float
    plant_name: str
    log_path: Path | None
    t0_ns: int = 0                 # device clock (ns) at sim time 0


_channel_seq = [0]


def _safe_time(transitions, t0_ns: int, after_s: float) -> float | None:
    from device.safety import State

    for tr in transitions:
        t = (tr.t_ns - t0_ns) * 1e-9
        if t >= after_s - 1e-9 and tr.to_state is State.FAULT:   # not the graceful stop at the end
            return t
    return None


def run_pass(name: str, *, duration_s: float, hil: HilConfig, severity_pct: float, policy_path: Path | None,
             faults: list[FaultSpec], mode: str, plant_kind: str, assist: bool, log_path: Path | None,
             seed: int, progress=None, table: GaitTable | None = None, calibration_path: Path | None = None,
             configure=None) -> PassResult:
    """One simulator + device run. The device's log goes to `log_path` (None: no log).

    ``calibration_path`` loads that calibration file into the device (its config's ``calibration.path``);
    ``configure`` (DeviceConfig -> DeviceConfig) may change the device config further before it is built.
    """
    from device.loop import build_controller
    from device.protocol import load_contract

    transport = hil.bus
    if mode == "lockstep" and transport.kind != "virtual":
        raise DemoError(f"lockstep needs the in-process virtual bus (frames must arrive before each step); "
                        f"bus.kind is {transport.kind!r}: use --realtime, or `afo-hil serve` for a separate controller")
    plant, plant_name = make_plant(plant_kind, hil, severity_pct, seed)
    table = table or load_gait_table(hil.playback)
    server = None
    if transport.kind == "virtual":
        _channel_seq[0] += 1
        transport = dataclasses.replace(transport, channel=f"{transport.channel}-{_channel_seq[0]}")
    elif transport.kind == "remote":
        server = RemoteCanServer(channel=transport.channel, host=transport.host, port=transport.port).start()
    url = server.url if server else None
    sim_bus = open_bus(transport, url)
    injector = FaultInjector(faults)
    mcu = McuEmulator(sim_bus, plant, SensorSuite(hil.sensors, seed),
                      dataclasses.replace(hil.mcu, assist=assist), injector, contract=load_contract())
    trace = Trace(table, mcu)
    lock_clock = SimClock()
    cfg = load_device_config(device_bus_dict(transport, url), policy_path, (log_path or Path(".")).parent,
                             calibration_path)
    if configure is not None:
        cfg = configure(cfg)
    logger = open_device_logger(log_path) if log_path is not None else None
    policy = RulePolicy() if policy_path is None else None
    ctl = None
    t_wall = time.perf_counter()
    try:
        clock = lock_clock if mode == "lockstep" else time.monotonic_ns
        ctl = build_controller(cfg, logger=logger, policy=policy, clock=clock)
        if mode == "lockstep":
            t0_ns = lock_clock.start_ns
            _run_lockstep(ctl, plant, mcu, lock_clock, cfg, hil, duration_s, trace, injector, progress)
            dev_summary = ctl.summary().as_dict()
        else:
            t0_ns = time.monotonic_ns()
            dev_summary = _run_realtime(ctl, plant, mcu, cfg, hil, duration_s, trace, injector, progress)
    finally:
        if ctl is not None:
            ctl.bus.shutdown()
        sim_bus.shutdown()
        if server is not None:
            server.stop()
    wall = time.perf_counter() - t_wall
    if logger is not None:
        logger.log("/run/summary", lock_clock() if mode == "lockstep" else time.monotonic_ns(), dev_summary)
        logger.close()
        dev_summary["frames_logged"] = count_mcap(log_path).get("/can/rx", 0)
    transitions = list(ctl.safety.transitions)
    for rec in injector.records:
        rec.device_safe_t = _safe_time(transitions, t0_ns, rec.injected_t)
    return PassResult(
        name=name, trace=trace.array(), mcu=mcu, device_summary=dev_summary,
        faults=[r.to_dict() for r in injector.records],
        transitions=[{"t": (tr.t_ns - t0_ns) * 1e-9, "from": tr.from_state.name, "to": tr.to_state.name,
                      "reason": tr.reason} for tr in transitions],
        wall_s=wall, plant_name=plant_name, log_path=log_path, t0_ns=t0_ns)


def _auto_reset(ctl, injector: FaultInjector, t: float, hil: HilConfig, done: set) -> None:
    """After a fault has cleared for `auto_reset_s`, reset a device latched in FAULT."""
    from device.safety import State

    if hil.auto_reset_s <= 0 or ctl.safety.state is not State.FAULT:
        return
    for i, rec in enumerate(injector.records):
        if i not in done and rec.cleared_t is not None and t >= rec.cleared_t + hil.auto_reset_s \
                and not injector.active:
            done.add(i)
            ctl.request_reset()


def _log_backpressure(logger, max_pending: int = 8192) -> None:
    """Lockstep runs faster than real time, so the device's log writer thread can fall behind its
    never-blocking queue and drop messages; between lockstep chunks, wait for it once the backlog
    exceeds ``max_pending`` messages (the paced real-time loop needs no such wait)."""
    stats = getattr(logger, "stats", None)
    if stats is None:
        return
    st = stats()
    if sum(st.accepted.values()) - sum(st.written.values()) > max_pending:
        logger.flush(timeout=30.0)


def _run_lockstep(ctl, plant, mcu, clock, cfg, hil, duration_s, trace, injector, progress) -> None:
    from device.safety import State

    resets: set[int] = set()

    def step(now_ns: int):
        t = (now_ns - clock.start_ns) * 1e-9
        _auto_reset(ctl, injector, t, hil, resets)
        return ctl.step(now_ns)

    loop = Lockstep(plant, mcu, step, clock, hil.mcu.rate_hz, cfg.rate_hz, on_tick=trace)
    chunk = 0.1
    t = 0.0
    while t < duration_s - 1e-9:
        t = min(duration_s, t + chunk)
        loop.advance(t)
        _log_backpressure(ctl.logger)
        if progress is not None:
            progress(t)
    # Graceful end: fade out and vent, like `run()` does at its end.
    ctl.request_stop()
    t_end = duration_s + cfg.safety.fade_out_s + 0.05
    while ctl.safety.state in (State.RUNNING, State.STOPPING) and t < t_end:
        t += 0.01
        loop.advance(t)
    mcu.drain(loop.result.sim_time_s)     # the MCU reads the device's last frames too


def _run_realtime(ctl, plant, mcu, cfg, hil, duration_s, trace, injector, progress) -> dict:
    rt = RealtimeMcu(plant, mcu, hil.mcu.rate_hz, on_tick=trace)
    result: dict = {}

    def controller() -> None:
        result["summary"] = ctl.run(duration_s=duration_s)

    th = threading.Thread(target=controller, name="device-loop", daemon=True)
    rt.start(duration_s + cfg.safety.fade_out_s + 0.2)
    th.start()
    t0 = time.monotonic()
    resets: set[int] = set()
    while th.is_alive():
        th.join(0.1)
        t = time.monotonic() - t0
        _auto_reset(ctl, injector, mcu._now, hil, resets)
        if progress is not None:
            progress(min(t, duration_s))
    rt.stop()
    if rt.error is not None:
        raise DemoError(f"MCU thread failed: {type(rt.error).__name__}: {rt.error}")
    summary = result["summary"].as_dict()
    summary["mcu_timing"] = {"ticks": rt.stats.ticks, "missed": rt.stats.missed,
                             "achieved_rate_hz": rt.stats.achieved_rate_hz}
    return summary


# ----------------------------------------------------------------------------- the demo
@dataclass(frozen=True)
class DemoOptions:
    duration_s: float = 10.0
    out_dir: Path = Path("out/demo")
    severity_pct: float = 87.5
    policy: str | None = None
    mode: str = "lockstep"
    faults: str | None = None
    plant: str | None = None          # None: from the HIL config (auto)
    seed: int | None = None
    hil_config: str | None = None
    unassisted: bool | None = None
    plots: bool = True
    calibration: str | None = None    # calibration YAML loaded into the device (None: the device config's)


def run_demo(opts: DemoOptions) -> dict:
    """Run the demo; returns the summary dict (also written to OUT/summary.json)."""
    from tqdm import tqdm

    if not (opts.duration_s > 0 and math.isfinite(opts.duration_s)):
        raise DemoError(f"--duration must be > 0 s, got {opts.duration_s}")
    if opts.mode not in ("lockstep", "realtime"):
        raise DemoError(f"mode must be lockstep or realtime, got {opts.mode!r}")
    hil = load_hil_config(opts.hil_config)
    if opts.mode == "lockstep" and hil.bus.kind != "virtual":
        raise DemoError(f"lockstep needs the in-process virtual bus; the HIL config's bus.kind is "
                        f"{hil.bus.kind!r}: use --realtime, or `afo-hil serve` for a separate controller")
    seed = hil.seed if opts.seed is None else opts.seed
    plant_kind = choose_plant_kind(opts.plant or hil.plant_kind, hil, opts.severity_pct, seed)
    faults = load_fault_script(opts.faults) if opts.faults else []
    out = Path(opts.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    policy_path, policy_desc = resolve_policy(opts.policy, _peek_device_config())
    say(f"policy: {policy_desc}")
    calibration_path = check_calibration_file(opts.calibration) if opts.calibration else None
    if calibration_path is not None:
        say(f"calibration: {calibration_path}")
    table = load_gait_table(hil.playback)
    unassisted = hil.unassisted_baseline if opts.unassisted is None else opts.unassisted
    passes = [("assisted", True)] + ([("unassisted", False)] if unassisted else [])
    if not unassisted:
        (out / "unassisted.mcap").unlink(missing_ok=True)    # no stale baseline log beside this run's
    results: dict[str, PassResult] = {}
    for name, assist in passes:
        with tqdm(total=round(opts.duration_s, 3), desc=f"{name} ({opts.mode})", unit="sim s",
                  bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} sim s [{elapsed}<{remaining}]") as bar:
            def progress(t: float, bar=bar) -> None:
                bar.n = round(min(t, opts.duration_s), 3)
                bar.refresh()

            results[name] = run_pass(
                name, duration_s=opts.duration_s, hil=hil, severity_pct=opts.severity_pct,
                policy_path=policy_path, faults=faults if assist else [], mode=opts.mode,
                plant_kind=plant_kind, assist=assist,
                log_path=out / ("run.mcap" if assist else "unassisted.mcap"),
                seed=seed, progress=progress, table=table, calibration_path=calibration_path)
    a = results["assisted"]
    u = results.get("unassisted")
    summary = {
        "frames_sent": a.mcu.stats.frames_sent,
        "frames_received": a.device_summary.get("frames_received"),
        "frames_logged": a.device_summary.get("frames_logged"),
        "faults": a.faults,
        "latency_us": latency_stats_us(a.mcu.latencies_ns),
        "ankle_rmse_deg": rmse_deg(a.trace),
        "ankle_rmse_unassisted_deg": rmse_deg(u.trace) if u else None,
        "peak_phri_bw": peak_phri_bw(a.trace),
        "calibration": str(calibration_path) if calibration_path else None,
        "observation_rms_error": observation_error(a.log_path, a.trace, a.t0_ns) if a.log_path else {},
        "mode": opts.mode,
        "plant": a.plant_name,
        "policy": policy_desc,
        "severity_pct": opts.severity_pct,
        "duration_s": opts.duration_s,
        "seed": seed,
        "pc_frames_sent": a.device_summary.get("frames_sent"),
        "mcu_frames_received": a.mcu.stats.frames_received,
        "mcu": dataclasses.asdict(a.mcu.stats),
        "device": a.device_summary,
        "safety_transitions": a.transitions,
        "wall_s": {k: r.wall_s for k, r in results.items()},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
    if opts.plots:
        from hil_sim.plots import gait_cycle_plots

        pngs = gait_cycle_plots(a.trace, u.trace if u else None, table, out)
        summary["plots"] = [str(p) for p in pngs]
    return summary


def _peek_device_config():
    try:
        from device.config import config_from_dict, load_config

        return load_config(DEFAULT_DEVICE_CONFIG) if DEFAULT_DEVICE_CONFIG.is_file() else config_from_dict({}, DEVICE_DIR)
    except Exception as exc:   # noqa: BLE001 - reported properly when the pass builds the controller
        say(f"notice: device config not readable yet ({exc})")
        return None


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, float) and not math.isfinite(o):
        return None
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
