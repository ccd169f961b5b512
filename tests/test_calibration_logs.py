"""Reading device logs (both /sensors layouts, indexed and plain MCAP), every bad-log error, and the CLI."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from calibration.cli import main
from calibration.errors import CalibrationError
from calibration.log_reader import read_trial, sample_times
from calibration.pipeline import calibrate_logs
from calibration.signals import fsr_force
from calibration.synthetic import SyntheticTrialConfig, generate_signals, write_synthetic_log
from device.calibration import load_calibration


@pytest.fixture(scope="module")
def good_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("logs") / "walk.mcap"
    write_synthetic_log(path, SyntheticTrialConfig(duration_s=30.0, seed=11))
    return path


def _write_plain(path, topic_messages, chunking=True):
    """MCAP with JSON messages; topic_messages: {topic: [dict, ...]} (t_mono in s)."""
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=chunking, compression=CompressionType.NONE)
        w.start()
        sid = w.register_schema("any", "jsonschema", b'{"type": "object"}')
        for topic, msgs in topic_messages.items():
            ch = w.register_channel(topic, "json", sid)
            for m in msgs:
                ts = int(m["t_mono"] * 1e9) if isinstance(m["t_mono"], float) else int(m["t_mono"])
                w.add_message(ch, ts, json.dumps(m).encode(), ts)
        w.finish()


def test_indexed_fast_path_matches_library_reader(good_log):
    tr = read_trial(good_log)
    angles, cmds = [], []
    with open(good_log, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages(topics=["/sensors", "/action"]):
            m = json.loads(msg.data)
            (angles if ch.topic == "/sensors" else cmds).append(m["EncCount"] if ch.topic == "/sensors" else m["command"])
    np.testing.assert_array_equal(tr.sensors["angle"], angles)
    np.testing.assert_array_equal(tr.command, cmds)
    assert tr.sensor_t.size == 30000 and not tr.truncated
    assert tr.duration_s == pytest.approx(29.999, abs=1e-6)


def test_unchunked_log_uses_generic_reader(tmp_path):
    truth, sensors, at, u = generate_signals(SyntheticTrialConfig(duration_s=3.0, seed=1))
    msgs = [{"t_mono": float(t), "sample_id": i % 4096, **{k: float(v[i]) for k, v in sensors.items()}}
            for i, t in enumerate(truth.t)]
    _write_plain(tmp_path / "plain.mcap", {"/sensors": msgs}, chunking=False)
    tr = read_trial(tmp_path / "plain.mcap")
    np.testing.assert_allclose(tr.sensors["angle"], sensors["EncCount"])
    assert tr.command.size == 0


def test_device_logger_layout(tmp_path):
    """/sensors as device.loop writes it: SI names, FSR forces in N, integer ns stamps that repeat."""
    from device.logging import open_run_logger

    cfg = SyntheticTrialConfig(duration_s=25.0, seed=4, fsr_zero_heel=0, fsr_zero_fore=0)
    truth, sensors, at, u = generate_signals(cfg)
    log = open_run_logger(tmp_path / "dev.mcap")
    t0 = 5_000_000_000
    heel = fsr_force(sensors["FSR_RIGHT.HeelCode"])
    fore = fsr_force(sensors["FSR_RIGHT.ForeCode"])
    j = 0
    for i in range(truth.t.size):
        arrival = t0 + (i // 2) * 2_000_000 + 2_000_000          # two samples per 2 ms control cycle
        log.log("/sensors", arrival, {"t_mono": arrival, "sample_id": i % 4096,
                                      "orthosis_angle": float(sensors["EncCount"][i]),
                                      "cable_force": float(sensors["LcCode"][i]),
                                      "grf_r_heel": float(heel[i]), "grf_r_fore": float(fore[i]),
                                      "grf_r_total": float(heel[i] + fore[i])})
        while j < at.size and at[j] <= truth.t[i]:
            ts = t0 + int(round(at[j] * 1e9))
            log.log("/action", ts, {"t_mono": ts, "sample_id": i % 4096, "raw": float(u[j]), "command": float(u[j]),
                                    "valve": 1, "state": "RUNNING"})
            j += 1
    log.close()
    tr = read_trial(tmp_path / "dev.mcap")
    # acquisition times rebuilt from the sample ids: exact 1 ms steps despite the coarse stamps
    np.testing.assert_allclose(np.diff(tr.sensor_t), 1e-3, atol=1e-9)
    np.testing.assert_allclose(tr.sensors["heel_r"], np.clip(sensors["FSR_RIGHT.HeelCode"], 0, 4094), atol=1e-6)
    res = calibrate_logs([tmp_path / "dev.mcap"])
    assert abs(res.calibration.actuator.delay_s - cfg.delay_s) < 0.005
    assert res.calibration.channel("ankle_angle_r").scale == pytest.approx(cfg.angle_scale, rel=0.02)


def test_sample_times_resolve_wraps_across_gaps():
    t = np.arange(12000) * 1e-3
    keep = np.ones(t.size, dtype=bool)
    keep[3000:8000] = False                                        # 5 s gap: longer than one 4.096 s wrap
    sid = np.arange(12000) % 4096
    arrival = np.round(t[keep] / 0.004) * 0.004 + 0.0021            # coarse, late stamps
    out, k = sample_times(arrival, sid[keep].astype(float))
    assert k.all()
    np.testing.assert_allclose(out - out[0], t[keep] - t[keep][0], atol=2e-5)


def test_not_an_mcap_file(tmp_path):
    p = tmp_path / "calibration.yaml"
    p.write_text("calibration_version: 1\n")
    with pytest.raises(CalibrationError, match="not an MCAP file"):
        read_trial(p)
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(CalibrationError, match="not an MCAP file"):
        read_trial(tmp_path / "empty.mcap")
    with pytest.raises(CalibrationError, match="not found"):
        read_trial(tmp_path / "missing.mcap")


def test_truncated_file(tmp_path, good_log):
    data = good_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    with pytest.raises(CalibrationError, match="truncated.*--allow-truncated"):
        read_trial(cut)
    tr = read_trial(cut, allow_truncated=True)
    assert tr.truncated and 10000 < tr.sensor_t.size < 30000
    np.testing.assert_array_equal(tr.sensors["angle"], read_trial(good_log).sensors["angle"][: tr.sensor_t.size])


def test_missing_channels(tmp_path):
    msgs = [{"t_mono": i * 1e-3, "sample_id": i, "EncCount": 0.1} for i in range(500)]
    _write_plain(tmp_path / "noFSR.mcap", {"/sensors": msgs})
    with pytest.raises(CalibrationError, match=r"lacks channel\(s\) \['heel_r', 'fore_r'\]"):
        read_trial(tmp_path / "noFSR.mcap")
    _write_plain(tmp_path / "nosensors.mcap", {"/action": [{"t_mono": 0.0, "command": 0.0}]})
    with pytest.raises(CalibrationError, match="no /sensors messages"):
        read_trial(tmp_path / "nosensors.mcap")


def test_no_gait_cycles_and_too_few_steps(tmp_path):
    write_synthetic_log(tmp_path / "stand.mcap", SyntheticTrialConfig(duration_s=15.0, standing_s=15.0, seed=2))
    with pytest.raises(CalibrationError, match="no gait cycles found"):
        calibrate_logs([tmp_path / "stand.mcap"])
    write_synthetic_log(tmp_path / "short.mcap", SyntheticTrialConfig(duration_s=6.0, standing_s=0.5, seed=2,
                                                                       missed_steps=0))
    with pytest.raises(CalibrationError, match="too few steps"):
        calibrate_logs([tmp_path / "short.mcap"])


def test_cli_writes_calibration_and_report(tmp_path, good_log, capsys):
    out = tmp_path / "cal.yaml"
    rc = main([str(good_log), "-o", str(out), "--report", str(tmp_path / "rep"), "-q"])
    assert rc == 0
    cal = load_calibration(out)
    assert cal.channel("ankle_angle_r").r2 > 0.95
    assert cal.source_logs[0].path == str(good_log)
    files = {p.name for p in (tmp_path / "rep").iterdir()}
    assert {"profile_ankle_angle_r.png", "profile_grf_r_vertical.png", "actuator_fit.png", "summary.json",
            "profiles.png"} <= files
    # a before/after gait-cycle plot for every channel the file calibrates (the left foot is mirrored here)
    assert {f"profile_{c}.png" for c in cal.channels} <= files
    assert all((tmp_path / "rep" / f).stat().st_size > 5000 for f in files if f.endswith(".png"))
    summary = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert summary["actuator"]["delay_s"] == pytest.approx(cal.actuator.delay_s)
    assert summary["cycles"][0]["rejected"] >= 1


def test_cli_bad_log_keeps_existing_output(tmp_path, capsys):
    out = tmp_path / "cal.yaml"
    out.write_text("calibration_version: 1\n")
    bad = tmp_path / "bad.mcap"
    bad.write_text("hello")
    assert main([str(bad), "-o", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert "not an MCAP file" in err and "afo-calibrate: error" in err
    assert out.read_text() == "calibration_version: 1\n"          # nothing lost
    assert main([str(bad), "-o", str(out), "-q", "--body-weight-n", "75"]) == 2
    assert "not a mass in kg" in capsys.readouterr().err


def test_multiple_logs_pool_cycles(tmp_path, good_log):
    other = tmp_path / "other.mcap"
    write_synthetic_log(other, SyntheticTrialConfig(duration_s=20.0, seed=12, standing_s=0.0))
    shutil.copy(good_log, tmp_path / "a.mcap")
    res = calibrate_logs([tmp_path / "a.mcap", other])
    assert len(res.calibration.source_logs) == 2
    assert res.n_cycles == sum(tr.cycles.n for tr in res.trials) >= 25
    assert yaml.safe_load(yaml.safe_dump(res.calibration.to_dict()))["source_logs"][1]["path"] == str(other)


def _bad_logs(tmp_path, good_log):
    """Each kind of unusable log, with the words its error must contain."""
    cases = {}
    write_synthetic_log(tmp_path / "stand.mcap", SyntheticTrialConfig(duration_s=12.0, standing_s=12.0, seed=3))
    cases["no gait cycles"] = (tmp_path / "stand.mcap", ["no gait cycles found", "record walking trials"])
    write_synthetic_log(tmp_path / "short.mcap", SyntheticTrialConfig(duration_s=5.0, standing_s=0.5, seed=3,
                                                                       missed_steps=0))
    cases["too few steps"] = (tmp_path / "short.mcap", ["too few steps", "need at least 5", "longer walking trial"])
    msgs = [{"t_mono": i * 1e-3, "sample_id": i % 4096, "EncCount": 0.1, "LcCode": 0.0} for i in range(3000)]
    _write_plain(tmp_path / "noFSR.mcap", {"/sensors": msgs})
    cases["missing channels"] = (tmp_path / "noFSR.mcap", ["lacks channel(s) ['heel_r', 'fore_r']", "right FSR insole"])
    _write_plain(tmp_path / "noSensors.mcap", {"/action": [{"t_mono": 0.0, "command": 0.0}]})
    cases["no sensor topic"] = (tmp_path / "noSensors.mcap", ["no /sensors messages"])
    data = good_log.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    cases["truncated"] = (tmp_path / "cut.mcap", ["truncated or damaged", "--allow-truncated"])
    (tmp_path / "head.mcap").write_bytes(data[:40])
    cases["truncated in the header"] = (tmp_path / "head.mcap", ["truncated or damaged", "0 /sensors messages",
                                                                 "nothing can be recovered"])
    _write_plain(tmp_path / "tiny.mcap", {"/sensors": [{**m, "HeelCode": 0, "ForeCode": 0} for m in msgs[:50]]})
    cases["too short"] = (tmp_path / "tiny.mcap", ["only 50 sensor samples", "longer trial"])
    (tmp_path / "notes.txt").write_text("walk 1: 30 steps\n")
    cases["not an MCAP file"] = (tmp_path / "notes.txt", ["not an MCAP file"])
    cases["missing file"] = (tmp_path / "nope.mcap", ["log file not found"])
    return cases


def test_cli_every_bad_log_error(tmp_path, good_log, capsys, request):
    """Every unusable log gives exit code 2, one clear message naming the file and the fix, and no output."""
    cases = _bad_logs(tmp_path, good_log)
    for kind, (path, words) in cases.items():
        out = tmp_path / f"cal_{kind.replace(' ', '_')}.yaml"
        rc = main([str(path), "-o", str(out), "--report", str(tmp_path / "rep"), "-q"])
        err = capsys.readouterr().err
        if request.config.getoption("capture") == "no":      # -s: show the messages
            with capsys.disabled():
                print(f"\n{kind}: {err.strip()}")
        assert rc == 2, kind
        assert err.startswith("afo-calibrate: error: ") and err.count("\n") == 1, (kind, err)
        assert str(path) in err, (kind, err)
        for w in words:
            assert w in err, (kind, w, err)
        assert "Traceback" not in err
        assert not out.exists() and not (tmp_path / "rep").exists(), kind
    # a good log next to a bad one fails the whole run (the file would claim both as sources)
    assert main([str(good_log), str(cases["truncated"][0]), "-o", str(tmp_path / "x.yaml"), "-q"]) == 2
    assert "truncated" in capsys.readouterr().err and not (tmp_path / "x.yaml").exists()


def test_null_sensor_values_are_dropped_or_refused(tmp_path):
    """The device logs non-finite numbers as null: a few null encoder/FSR samples become gaps (their cycles
    are rejected, the fit is unaffected); a log that is mostly null is refused with a clear message."""
    cfg = SyntheticTrialConfig(duration_s=30.0, seed=13, standing_s=0.0, missed_steps=0)
    truth, sensors, at, u = generate_signals(cfg)
    rng = np.random.default_rng(0)
    holes = np.zeros(truth.t.size, dtype=bool)
    for start in rng.choice(truth.t.size - 200, size=4, replace=False):
        holes[start:start + 150] = True                        # four 150 ms stretches of null encoder values

    def messages(null):
        out = []
        for i, t in enumerate(truth.t):
            m = {"t_mono": float(t), "sample_id": i % 4096, **{k: float(v[i]) for k, v in sensors.items()}}
            if null[i]:
                m["EncCount"] = None
            out.append(m)
        return out

    actions = [{"t_mono": float(t), "command": float(c)} for t, c in zip(at, u)]
    _write_plain(tmp_path / "holes.mcap", {"/sensors": messages(holes), "/action": actions})
    res = calibrate_logs([tmp_path / "holes.mcap"])
    assert res.trials[0].t.size == truth.t.size - holes.sum()
    assert res.trials[0].cycles.rejected >= 1
    assert res.calibration.channel("ankle_angle_r").scale == pytest.approx(cfg.angle_scale, rel=0.02)
    mostly = np.ones(truth.t.size, dtype=bool)
    mostly[:5000] = False
    _write_plain(tmp_path / "dead.mcap", {"/sensors": messages(mostly), "/action": actions})
    with pytest.raises(CalibrationError, match=r"83 % of the /sensors samples have no valid encoder.*sensor cables"):
        calibrate_logs([tmp_path / "dead.mcap"])
