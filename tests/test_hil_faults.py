"""Fault scripts (YAML) and the injector's effect on codes and frames."""

import pytest

from device.protocol import BadCrc, load_contract
from hil_sim.faults import FaultInjector, FaultScriptError, load_fault_script, parse_faults
from hil_sim.plant import ReferencePlaybackPlant
from hil_sim.sensor_models import RawSample

DB = load_contract()


def frames(sid: int):
    return [(DB.frame_id(n), n, DB.encode_raw(n, codes, counter=sid % 16, sample_id=sid))
            for n, codes in (("ENCODER", {"EncCount": 100}), ("LOADCELL", {"LcCode": 5}))]


def truth_at(t: float):
    plant = ReferencePlaybackPlant()
    plant.step(int(round(t / plant.dt)))
    return plant.truth()


@pytest.fixture(scope="module")
def standing():
    return truth_at(0.0)


def test_script_from_yaml_file(tmp_path):
    p = tmp_path / "f.yaml"
    p.write_text("faults:\n  - {kind: drop, at: 1.5, duration_s: 0.2, frames: [ENCODER]}\n"
                 "  - {kind: bad_crc, at: {heel_strike: 2}}\n"
                 "  - {kind: nan_code, at: {toe_off: 1}, frame: FSR_LEFT, signal: ForeCode}\n")
    specs = load_fault_script(p)
    assert [s.kind for s in specs] == ["drop", "bad_crc", "nan_code"]
    assert specs[0].trigger.time_s == 1.5 and specs[0].frames == ("ENCODER",)
    assert specs[1].trigger.event == "heel_strike" and specs[1].trigger.n == 2
    assert (specs[2].frame, specs[2].signal) == ("FSR_LEFT", "ForeCode")


@pytest.mark.parametrize("entry, match", [
    ({"kind": "melt", "at": 1}, "not one of"),
    ({"kind": "drop"}, "'at' is required"),
    ({"kind": "drop", "at": {"heel_strike": 0}}, "integer >= 1"),
    ({"kind": "drop", "at": -1}, ">= 0"),
    ({"kind": "drop", "at": 1, "frames": ["GYRO"]}, "unknown"),
    ({"kind": "stuck_sensor", "at": 1, "frame": "ENCODER", "signal": "LcCode"}, "not in frame"),
    ({"kind": "drop", "at": 1, "colour": "red"}, "unknown key"),
    ({"kind": "counter_jump", "at": 1, "jump": 16}, "1..15"),
])
def test_bad_scripts_say_what_is_wrong(entry, match):
    with pytest.raises(FaultScriptError, match=match):
        parse_faults({"faults": [entry]})


def test_missing_file_and_bad_yaml(tmp_path):
    with pytest.raises(FaultScriptError, match="not found"):
        load_fault_script(tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("faults: [ {kind: drop")
    with pytest.raises(FaultScriptError, match="YAML"):
        load_fault_script(bad)


def test_time_trigger_and_expiry_are_recorded(standing):
    inj = FaultInjector(parse_faults([{"kind": "drop", "at": 0.010, "duration_s": 0.005}]))
    out = []
    for k in range(20):
        t = k * 0.001
        inj.update(t, standing)
        out.append(len(inj.tx(t, frames(k))))
    assert out[:10] == [2] * 10 and out[10:15] == [0] * 5 and out[15:] == [2] * 5
    rec = inj.records[0]
    assert rec.injected_t == pytest.approx(0.010) and rec.cleared_t == pytest.approx(0.015)


def test_heel_strike_trigger_counts_from_the_start():
    plant = ReferencePlaybackPlant()
    inj = FaultInjector(parse_faults([{"kind": "heartbeat_loss", "at": {"heel_strike": 1}}]))
    period = plant.table.period
    for _ in range(int(1.5 * period / 0.001)):
        plant.step(2)
        tr = plant.truth()
        inj.update(tr.time, tr)
    assert len(inj.records) == 1
    assert inj.records[0].injected_t == pytest.approx(period, abs=0.01)   # the first strike after t=0


def test_frame_faults(standing):
    def run(kind, **kw):
        inj = FaultInjector(parse_faults([{"kind": kind, "at": 0.0, "duration_s": 0.0025, **kw}]))
        sent = []
        for k in range(5):
            inj.update(k * 0.001, standing)
            sent.append(inj.tx(k * 0.001, frames(k)))
        return sent

    dup = run("duplicate", frames=["LOADCELL"])
    assert [n for _, n, _ in dup[0]] == ["ENCODER", "LOADCELL", "LOADCELL"]
    delayed = run("delay", delay_s=0.002, frames=["ENCODER"])
    assert [n for _, n, _ in delayed[0]] == ["LOADCELL"]
    assert any(n == "ENCODER" and DB.decode(i, d).sample_id == 0 for i, n, d in delayed[2])
    reordered = run("reorder")
    sids = [DB.decode(i, d).sample_id for batch in reordered for i, _, d in batch]
    assert sids == [1, 1, 0, 0, 3, 3, 2, 2, 4, 4]          # pairwise swaps, nothing lost
    corrupted = run("bad_crc", frames=["ENCODER"])
    fid, _, data = corrupted[0][0]
    with pytest.raises(BadCrc):
        DB.decode(fid, data)


def test_sensor_code_faults(standing):
    raw = RawSample(frames={"ENCODER": {"EncCount": 10}, "FSR_RIGHT": {"HeelCode": 100, "ForeCode": 50}})
    inj = FaultInjector(parse_faults([
        {"kind": "stuck_sensor", "at": 0.0, "frame": "ENCODER"},
        {"kind": "nan_code", "at": 0.0, "frame": "FSR_RIGHT", "signal": "ForeCode"},
    ]))
    inj.update(0.0, standing)
    a = inj.mutate_codes(raw)
    b = inj.mutate_codes(RawSample(frames={"ENCODER": {"EncCount": 99}, "FSR_RIGHT": {"HeelCode": 1, "ForeCode": 2}}))
    assert a.frames["ENCODER"]["EncCount"] == 10 and b.frames["ENCODER"]["EncCount"] == 10   # frozen
    assert b.frames["FSR_RIGHT"]["ForeCode"] == 4095
    assert raw.frames["ENCODER"]["EncCount"] == 10          # the input is not modified
    sat = FaultInjector(parse_faults([{"kind": "saturated_sensor", "at": 0.0, "frame": "ENCODER"}]))
    sat.update(0.0, standing)
    assert sat.mutate_codes(raw).frames["ENCODER"]["EncCount"] == 0x7FFF
