"""Security (issue 9): frames from unexpected ids or with bad E2E never reach the policy; an artifact
whose sha256 does not match the config is refused; configs and artifacts never execute code."""

from __future__ import annotations

import io
import pickle
import re
import shutil
import subprocess
import sys
import uuid
import zipfile
from pathlib import Path

import can
import pytest
import yaml
from test_device_support import make_policy_onnx

from device.calibration import CalibrationFileError, load_calibration
from device.config import ConfigError, config_from_dict, load_config
from device.loop import SetupError, build_controller
from device.policy import PolicyError, PolicyRunner, file_sha256
from device.protocol import load_contract
from device.safety import State
from device.scripted_mcu import GaitScript, ScriptedMcu

ROOT = Path(__file__).resolve().parent.parent
T0 = 10_000_000_000
CODEC = load_contract()
ENC_ID = CODEC.frame_id("ENCODER")
LSB = CODEC.frame("ENCODER").signal("EncCount").factor
EVIL_ANGLE = round(0.654321 / LSB) * LSB      # in range, and never produced by the scripted gait


class RecordingPolicy:
    """Delegates to the real ONNX policy and records every observation the loop feeds it."""

    def __init__(self, inner):
        self.inner, self.seen = inner, []

    def run(self, obs):
        self.seen.append(tuple(float(v) for v in obs))
        return self.inner.run(obs)


class Rig:
    def __init__(self, policy_path: Path, tmp: Path):
        channel = f"sec-{uuid.uuid4().hex}"
        self.cfg = config_from_dict({"policy": {"path": str(policy_path)}, "bus": {"channel": channel}}, tmp)
        self.buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
        self.mcu = ScriptedMcu(self.buses[1], GaitScript())
        self.attacker = self.buses[2]
        self.policy = RecordingPolicy(PolicyRunner.load(policy_path))
        self.ctl = build_controller(self.cfg, bus=self.buses[0], policy=self.policy)
        self.dt = 1.0 / self.cfg.rate_hz
        self.k = 0

    def step(self, attack=None):
        t = self.k * self.dt
        self.mcu.step(t)
        if attack is not None:
            for msg in attack(self.k):
                self.attacker.send(msg)
        out = self.ctl.step(T0 + int(round(t * 1e9)))
        self.k += 1
        return out

    def close(self):
        for b in self.buses:
            b.shutdown()


@pytest.fixture
def rig(tmp_path):
    r = Rig(make_policy_onnx(tmp_path / "p.onnx"), tmp_path)
    yield r
    r.close()


def _evil_encoder(k: int, corrupt: bool) -> bytes:
    data = bytearray(CODEC.encode("ENCODER", {"EncCount": EVIL_ANGLE}, counter=k & 15, sample_id=k & 4095))
    if corrupt:
        data[0] ^= 0x5A
    return bytes(data)


def _saw_evil(policy: RecordingPolicy) -> bool:
    return any(abs(v - EVIL_ANGLE) < 1e-9 for obs in policy.seen for v in obs)


def test_foreign_and_extended_ids_never_reach_the_policy(rig):
    for _ in range(400):
        rig.step()
    assert rig.ctl.safety.state is State.RUNNING

    def attack(k):
        return [
            # a valid, CRC-correct ENCODER payload under a 29-bit id with the same number
            can.Message(arbitration_id=ENC_ID, data=_evil_encoder(k, False), is_extended_id=True),
            # ids that are not in the contract at all
            can.Message(arbitration_id=0x300 + (k % 64), data=_evil_encoder(k, False), is_extended_id=False),
            can.Message(arbitration_id=0x7FF, data=b"\xff" * 8, is_extended_id=False),
        ]

    n0 = len(rig.policy.seen)
    for _ in range(500):
        out = rig.step(attack)
    assert len(rig.policy.seen) > n0 + 100                # the policy kept running on real samples
    assert not _saw_evil(rig.policy)
    assert out.state is State.RUNNING, rig.ctl.safety.reason   # foreign traffic is not our E2E error
    assert rig.ctl.foreign_frames == 1500 and rig.ctl.e2e_errors == 0


def test_bad_e2e_frames_never_reach_the_policy(rig):
    for _ in range(400):
        rig.step()
    assert rig.ctl.safety.state is State.RUNNING
    rig.mcu.silent = True                                 # only the attacker talks now
    samples = rig.ctl.samples

    def attack(k):
        msgs = [can.Message(arbitration_id=ENC_ID, data=_evil_encoder(k, True), is_extended_id=False)]
        for name in ("LOADCELL", "FT_CUFF", "FSR_RIGHT", "FSR_LEFT"):     # complete the sample, bad CRCs
            spec = CODEC.frame(name)
            data = bytearray(CODEC.encode(name, {s.name: 0.0 for s in spec.payload}, counter=k & 15,
                                          sample_id=k & 4095))
            data[0] ^= 0xA5
            msgs.append(can.Message(arbitration_id=spec.frame_id, data=data, is_extended_id=False))
        return msgs

    for _ in range(50):
        out = rig.step(attack)
    assert rig.ctl.samples == samples                     # no sample assembled from bad frames
    assert not _saw_evil(rig.policy)
    assert out.state is State.FAULT and out.command == 0.0 and out.valve == 0
    assert "E2E" in rig.ctl.safety.reason or "stale" in rig.ctl.safety.reason


def test_sha256_mismatch_is_refused(tmp_path):
    p = make_policy_onnx(tmp_path / "p.onnx")
    good = file_sha256(p)
    wrong = ("0" if good[0] != "0" else "1") + good[1:]
    cfg = config_from_dict({"policy": {"path": str(p), "sha256": wrong}}, tmp_path)
    with pytest.raises(SetupError, match="sha256"):
        build_controller(cfg, bus=can.Bus(interface="virtual", channel=f"x-{uuid.uuid4().hex}"))
    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text(yaml.safe_dump({"policy": {"path": str(p), "sha256": wrong}}))
    r = subprocess.run([sys.executable, "-m", "device", "check", "--config", str(cfg_file)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "sha256" in r.stderr
    ok = config_from_dict({"policy": {"path": str(p), "sha256": good}}, tmp_path)
    bus = can.Bus(interface="virtual", channel=f"x-{uuid.uuid4().hex}")
    try:
        assert build_controller(ok, bus=bus).policy.sha256 == good
    finally:
        bus.shutdown()


PAYLOADS = [
    "!!python/object/apply:os.system ['touch {marker}']",
    "!!python/object/apply:subprocess.check_call [['touch', '{marker}']]",
    "!!python/object/new:os.system ['touch {marker}']",
    "!!python/name:os.system",
]


@pytest.mark.parametrize("payload", PAYLOADS)
def test_yaml_files_never_execute_code(tmp_path, payload):
    from hil_sim.demo import DemoError, load_hil_config
    from hil_sim.faults import FaultScriptError, load_fault_script

    marker = tmp_path / "pwned"
    evil = payload.format(marker=marker)
    docs = {
        "device config": (f"rate_hz: {evil}\n", load_config, ConfigError),
        "calibration": (f"calibration_version: {evil}\n", load_calibration, CalibrationFileError),
        "HIL config": (f"seed: {evil}\n", load_hil_config, DemoError),
        "fault script": (f"faults:\n  - kind: {evil}\n    at: 1\n", load_fault_script, FaultScriptError),
    }
    for what, (text, loader, err) in docs.items():
        f = tmp_path / f"{what.replace(' ', '_')}.yaml"
        f.write_text(text)
        with pytest.raises(err):
            loader(f)
        assert not marker.exists(), f"{what}: loading executed code"


class _Boom:
    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (shutil.copy, (__file__, self.marker))


def test_policy_artifacts_never_execute_code(tmp_path):
    marker = tmp_path / "pwned"
    pkl = pickle.dumps(_Boom(str(marker)))
    zbuf = io.BytesIO()
    with zipfile.ZipFile(zbuf, "w") as z:                  # an SB3-style checkpoint with a pickle inside
        z.writestr("policy.pth", pkl)
        z.writestr("data", pkl)
    for name, data in (("pickle.onnx", pkl), ("checkpoint.onnx", zbuf.getvalue()), ("model.zip", zbuf.getvalue())):
        f = tmp_path / name
        f.write_bytes(data)
        with pytest.raises(PolicyError):
            PolicyRunner.load(f)
        assert not marker.exists(), f"{name}: loading executed code"


# the one marshal use: records on the private pipe from the logger to its own writer process
_MARSHAL_OK = {("writer.py", "marshal.dumps("), ("writer_process.py", "rec = marshal.loads(p)")}


def test_device_sources_have_no_code_loading_paths():
    """No pickle / unsafe YAML / eval on the device; the one exec is the codec compiled from the DBC; the
    one marshal is the log's own pipe (values only: see the next test)."""
    bad = re.compile(r"\bimport pickle\b|\bpickle\.|\byaml\.load\(|\bunsafe_load\b|\beval\(|\bmarshal\.|"
                     r"\btorch\.load\b|\bexec\(")
    hits = []
    for py in (ROOT / "device").rglob("*.py"):
        for i, line in enumerate(py.read_text().splitlines(), 1):
            if not bad.search(line):
                continue
            if py.name == "layout.py" and "exec(code, env)" in line:
                continue
            if py.parent.name == "logging" and any(py.name == f and m in line and "marshal.load(" not in line
                                                   for f, m in _MARSHAL_OK):
                continue
            hits.append(f"{py.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not hits, hits


def test_log_writer_refuses_a_code_object_on_its_pipe(tmp_path):
    """marshal can carry code objects; the writer process only ever indexes plain records, so one that is
    not a tuple of values is counted as an error and never run."""
    import marshal

    from device.logging import McapLogger, read_log

    marker = tmp_path / "ran"
    code = compile(f"open({str(marker)!r}, 'w').write('x')", "<evil>", "exec")
    lg = McapLogger(tmp_path / "x.mcap")
    payload = marshal.dumps(code)
    assert lg._send(len(payload).to_bytes(4, "little") + payload)
    lg.log("/safety/state", 5, {"state": "FAULT", "reason": "after the bad record"})
    st = lg.close()
    assert not marker.exists()
    assert st.writer_failed is None and st.errors.get("record") == 1 and "code" in st.first_error
    assert [m["reason"] for _, _, m in read_log(tmp_path / "x.mcap")] == ["after the bad record"]


def test_dbc_names_cannot_inject_code(tmp_path):
    """The codec generator only takes `\\w+` names (repr-quoted) and numbers from the DBC."""
    from device.protocol.dbc import parse_dbc
    from device.protocol.errors import DbcError

    src = (ROOT / "device" / "afo.dbc").read_text()
    evil = src.replace("SG_ EncCount :", "SG_ EncCount');__import__('os').system('touch x');(' :", 1)
    try:
        db = parse_dbc(evil)
    except (DbcError, ValueError):
        return                                             # refused: fine
    assert all(re.fullmatch(r"\w+", s.name) for f in db.frames for s in f.signals)
