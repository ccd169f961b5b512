"""Property-based fuzzing (issue 9) of the CAN decoder, the controller's receive path and the config,
calibration and policy loaders: only the documented error type may ever come out. The long run is
`python -m bench.fuzz` (10^6 inputs, RELIABILITY.md)."""

from __future__ import annotations

import copy
import uuid
from pathlib import Path

import can
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from device.calibration import CalibrationFileError, load_calibration
from device.config import ConfigError, DeviceConfig, config_from_dict, load_config
from device.policy import PolicyError, PolicyRunner
from device.protocol import FrameError, load_contract

ROOT = Path(__file__).resolve().parent.parent
CODEC = load_contract()
IDS = [f.frame_id for f in CODEC.frames]
SHIPPED_CFG = yaml.safe_load((ROOT / "device" / "default_config.yaml").read_text())
SHIPPED_ONNX = (ROOT / "device" / "policies" / "example_orthosis_untrained.onnx").read_bytes()
FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
SLOWER = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FAST
@given(st.one_of(st.sampled_from(IDS), st.integers(-1, 1 << 30)), st.binary(max_size=16))
def test_decoder_raises_only_frame_errors(fid, data):
    try:
        CODEC.decode(fid, data)
    except FrameError:
        pass


@st.composite
def valid_frames(draw):
    spec = draw(st.sampled_from(CODEC.frames))
    sig = {s.name: draw(st.floats(s.minimum, s.maximum)) if s.maximum > s.minimum else s.minimum
           for s in spec.payload}
    return spec, CODEC.encode(spec.name, sig, draw(st.integers(0, 15)), draw(st.integers(0, 4095)))


@FAST
@given(valid_frames(), st.lists(st.integers(0, 63), min_size=1, max_size=2, unique=True))
def test_one_and_two_bit_errors_are_always_caught(frame, bits):
    spec, data = frame
    b = bytearray(data)
    for bit in bits:
        b[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(FrameError):
        CODEC.decode(spec.frame_id, bytes(b))


JSONISH = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.integers(min_value=10**309, max_value=10**400),
              st.integers(min_value=-(10**400), max_value=-(10**309)), st.floats(),
              st.text(max_size=20), st.just("\x00"), st.just("../../etc/passwd")),
    lambda kids: st.lists(kids, max_size=3) | st.dictionaries(st.text(max_size=8), kids, max_size=3),
    max_leaves=6)


def _paths(tree, prefix=()):
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))


PATHS = list(_paths(SHIPPED_CFG))


@FAST
@given(st.lists(st.tuples(st.sampled_from(PATHS), JSONISH, st.booleans()), min_size=1, max_size=3))
def test_config_tree_mutations_raise_only_config_errors(muts):
    tree = copy.deepcopy(SHIPPED_CFG)
    for path, value, delete in muts:
        parent = tree
        for k in path[:-1]:
            parent = parent.get(k) if isinstance(parent, dict) else None
        if not isinstance(parent, dict):
            continue
        if delete:
            parent.pop(path[-1], None)
        else:
            parent[path[-1]] = value
    try:
        assert isinstance(config_from_dict(tree, ROOT / "device"), DeviceConfig)
    except ConfigError:
        pass


@FAST
@given(st.binary(max_size=400) | st.text(max_size=400).map(str.encode))
def test_config_text_raises_only_config_errors(tmp_path, data):
    f = tmp_path / "c.yaml"
    f.write_bytes(data)
    try:
        load_config(f)
    except ConfigError:
        pass


@FAST
@given(st.binary(max_size=400))
def test_calibration_text_raises_only_calibration_errors(tmp_path, data):
    f = tmp_path / "cal.yaml"
    f.write_bytes(data)
    try:
        load_calibration(f)
    except CalibrationFileError:
        pass


@SLOWER
@given(st.lists(st.tuples(st.integers(0, len(SHIPPED_ONNX) - 1), st.integers(0, 255)), min_size=1, max_size=6),
       st.integers(0, len(SHIPPED_ONNX)))
def test_policy_artifact_mutations_raise_only_policy_errors(tmp_path, edits, cut):
    b = bytearray(SHIPPED_ONNX)
    for pos, val in edits:
        b[pos] = val
    f = tmp_path / "p.onnx"
    f.write_bytes(bytes(b[:cut]) if cut < 64 else bytes(b))
    try:
        PolicyRunner.load(f)
    except PolicyError:
        pass


@pytest.fixture(scope="module")
def controller_rig():
    from device.loop import build_controller
    from device.scripted_mcu import GaitScript, ScriptedMcu

    channel = f"fz-{uuid.uuid4().hex}"
    cfg = config_from_dict({"bus": {"channel": channel}, "logging": {"enabled": False}}, ROOT / "device")
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    rig = {"ctl": build_controller(cfg, bus=buses[0]), "mcu": ScriptedMcu(buses[1], GaitScript()),
           "fuzzer": buses[2], "k": 0}
    yield rig
    for b in buses:
        b.shutdown()


FRAMES = st.lists(st.tuples(st.one_of(st.sampled_from(IDS), st.integers(0, 0x7FF), st.integers(0, (1 << 29) - 1)),
                            st.binary(max_size=8), st.booleans(), st.booleans()), max_size=20)


@FAST
@given(FRAMES, st.booleans())
def test_controller_never_raises_on_any_traffic(controller_rig, frames, with_mcu):
    rig = controller_rig
    ctl = rig["ctl"]
    t = rig["k"] * 0.002
    rig["k"] += 1
    if with_mcu:
        rig["mcu"].step(t)
    for fid, data, ext, err in frames:
        if err:
            msg = can.Message(is_error_frame=True, is_extended_id=False, dlc=0)
        else:
            msg = can.Message(arbitration_id=fid if ext or fid < 0x800 else fid & 0x7FF, data=data, is_extended_id=ext)
        rig["fuzzer"].send(msg)
    out = ctl.step(10_000_000_000 + int(t * 1e9))
    assert 0.0 <= out.command <= 1.0 and out.valve in (0, 1)
    assert "internal error" not in ctl.safety.reason
    if ctl.safety.state.name == "FAULT" and rig["k"] % 7 == 0:
        ctl.request_reset()
