"""MCAP logger: messages read back with the mcap library, counts, drops, errors, custom topics."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from device.logging import LogError, McapLogger, UnknownTopic, open_run_logger, read_log

SAMPLE = {
    "/can/rx": {"id": 0x101, "data": "f113013901000000", "ok": True, "error": None},
    "/can/tx": {"id": 0x90, "data": "00" * 8},
    "/sensors": {"sample_id": 17, "orthosis_angle": 0.12, "grf_r_heel": 300.5},
    "/observation": {"sample_id": 17, "values": [0.1] * 8, "names": [f"o{i}" for i in range(8)]},
    "/action": {"sample_id": 17, "raw": 0.7, "command": 0.5},
    "/safety/state": {"state": "RUNNING", "reason": "armed and enabled"},
    "/timing": {"cycle": 3, "period_error_us": 4.5, "compute_us": 21.0, "overrun": False},
    "/run/summary": {"frames_received": 10, "frames_logged": 10, "frames_sent": 5, "timing": None},
}


def test_every_standard_topic_round_trips(tmp_path):
    path = tmp_path / "run.mcap"
    lg = open_run_logger(path, metadata={"config": "default.yaml"})
    t0 = time.monotonic_ns()
    for i, (topic, msg) in enumerate(SAMPLE.items()):
        assert lg.log(topic, t0 + i, dict(msg)) is True
    stats = lg.close()
    assert stats.writer_failed is None
    assert stats.accepted == stats.written | {t: 0 for t in stats.accepted if t not in stats.written}
    assert lg.counts() == {t: 1 for t in SAMPLE}
    got = list(r := read_log(path))
    assert r.complete and not r.truncated and r.error is None
    assert [(t, ts) for t, ts, _ in got] == [(t, t0 + i) for i, t in enumerate(SAMPLE)]
    for topic, ts, msg in got:
        assert msg == {"t_mono": ts, **SAMPLE[topic]}  # t_mono filled from the log time
    assert r.metadata["afo_run"]["config"] == "default.yaml"
    assert int(r.metadata["afo_run"]["monotonic_ns_at_open"]) <= t0
    assert set(r.schemas) == set(SAMPLE) and r.schemas["/can/rx"]["required"] == ["t_mono", "id", "data", "ok"]

    # the standard mcap reader (seeking, with summary) sees the same file: json + jsonschema
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(SAMPLE)
        enc = {(c.topic, c.message_encoding, summary.schemas[c.schema_id].encoding)
               for c in summary.channels.values()}
        assert enc == {(t, "json", "jsonschema") for t in SAMPLE}
        for schema, _channel, message in reader.iter_messages():
            assert json.loads(message.data)["t_mono"] == message.log_time == message.publish_time
            assert json.loads(schema.data)["type"] == "object"


def test_non_finite_numpy_and_bad_messages(tmp_path):
    path = tmp_path / "odd.mcap"
    with McapLogger(path) as lg:
        lg.log("/sensors", 1, {"sample_id": 1, "a": float("nan"), "b": np.float32(2.5), "c": -math.inf})
        lg.log("/observation", 2, {"sample_id": 1, "values": np.arange(8.0), "names": ["x"] * 8})
        lg.log("/sensors", 3, {"sample_id": 2, "bad": object()})
        lg.log("/timing", -5, {"cycle": 1, "period_error_us": 0, "compute_us": 0, "overrun": False})
        lg.log("/action", 4, "not a dict")
    st = lg.stats()
    assert st.written == {"/sensors": 1, "/observation": 1}
    assert st.errors == {"/sensors": 1, "/timing": 1, "/action": 1}
    assert st.sanitized == {"/sensors": 1}
    assert "object" in st.first_error
    msgs = [m for _, _, m in read_log(path)]
    assert msgs[0] == {"t_mono": 1, "sample_id": 1, "a": None, "b": 2.5, "c": None}
    assert msgs[1]["values"] == list(range(8))


def test_unknown_topic_and_registration(tmp_path):
    path = tmp_path / "topics.mcap"
    schema = {"type": "object", "properties": {"x": {"type": "number"}}, "title": "my.Topic"}
    lg = McapLogger(path, topics={"/extra": schema})
    with pytest.raises(UnknownTopic, match=r"register_topic\('/mine'"):
        lg.log("/mine", 1, {"x": 1})
    lg.register_topic("/mine")
    lg.register_topic("/mine")  # idempotent
    with pytest.raises(ValueError, match="different schema"):
        lg.register_topic("/mine", schema)
    with pytest.raises(ValueError, match="starting with '/'"):
        lg.register_topic("mine2", schema)
    assert lg.log("/mine", 5, {"x": 1}) and lg.log("/extra", 6, {"x": 2.0})
    lg.close()
    r = read_log(path)
    assert [(t, m["x"]) for t, _, m in r] == [("/mine", 1), ("/extra", 2.0)]
    assert r.schemas["/extra"] == schema


def test_full_queue_drops_are_counted_never_block(tmp_path):
    path = tmp_path / "drops.mcap"
    lg = McapLogger(path, queue_size=50)
    n = 20000
    results = [lg.log("/timing", i + 1, {"cycle": i, "period_error_us": 0.0, "compute_us": 0.0,
                                         "overrun": False}) for i in range(n)]
    st = lg.close()
    accepted, dropped = st.accepted["/timing"], st.dropped["/timing"]
    assert accepted + dropped == n and dropped == results.count(False) > 0
    assert st.written["/timing"] == accepted == lg.counts()["/timing"]
    cycles = [m["cycle"] for _, _, m in read_log(path)]
    assert len(cycles) == accepted and cycles == sorted(cycles)  # in order, exactly the accepted ones
    assert [i for i, ok in enumerate(results) if ok] == cycles
    assert lg.log("/timing", 1, {}) is False and lg.stats().dropped["/timing"] == dropped + 1  # after close


def test_quiet_log_is_durable_before_close(tmp_path):
    path = tmp_path / "quiet.mcap"
    lg = McapLogger(path, max_chunk_age_s=0.05)
    lg.log("/safety/state", 10, {"state": "FAULT", "reason": "e-stop"})
    deadline = time.monotonic() + 5.0
    while lg.stats().durable < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    r = read_log(path)  # the file is still open: no footer yet, but the chunk is there
    assert [m["reason"] for _, _, m in r] == ["e-stop"] and not r.complete
    assert lg.flush() is True
    lg.close()
    r = read_log(path)
    assert r.read_all() == [("/safety/state", 10, {"t_mono": 10, "state": "FAULT", "reason": "e-stop"})]
    assert r.complete


def test_truncated_copies_yield_complete_chunks_only(tmp_path):
    path = tmp_path / "full.mcap"
    lg = McapLogger(path, chunk_size=4096)
    for i in range(3000):
        lg.log("/can/rx", i + 1, {"id": 0x101, "data": f"{i:016x}", "ok": True, "error": None})
    st = lg.close()
    assert st.chunks > 20
    raw = path.read_bytes()
    full = [m["data"] for _, _, m in read_log(path)]
    assert len(full) == 3000
    previous = -1
    for cut in range(0, len(raw), max(1, len(raw) // 97)):
        p = tmp_path / "cut.mcap"
        p.write_bytes(raw[:cut])
        r = read_log(p)
        got = [m["data"] for _, _, m in r]
        assert got == full[: len(got)]  # a prefix, in order, nothing invented
        assert len(got) >= previous  # more file, never fewer messages
        previous = len(got)
        assert r.truncated and not r.complete and r.error
    # flipping a byte inside a chunk: stops at the last good chunk, no garbage
    bad = bytearray(raw)
    bad[len(raw) // 2] ^= 0xFF
    p.write_bytes(bytes(bad))
    r = read_log(p)
    got = [m["data"] for _, _, m in r]
    assert r.truncated and 0 < len(got) < 3000 and got == full[: len(got)]


def test_bad_paths_and_options(tmp_path):
    with pytest.raises(LogError, match="writable log directory"):
        McapLogger(tmp_path / "no" / "such" / "dir" / "x.mcap")
    with pytest.raises(LogError, match="compression"):
        McapLogger(tmp_path / "x.mcap", compression="gzip")
    with pytest.raises(FileNotFoundError, match="cannot open log"):
        list(read_log(tmp_path / "missing.mcap"))


def test_writer_nice_lowers_only_the_writer_process(tmp_path):
    import os
    import threading

    me = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    lg = McapLogger(tmp_path / "nice.mcap", writer_nice=3)
    assert lg.flush()
    assert lg.writer_pid is not None and lg.writer_pid != os.getpid() and lg.nice_note is None
    assert lg.writer_tid is None   # (rt_writer=False: a SCHED_FIFO loop leaves the writer alone)
    assert os.getpriority(os.PRIO_PROCESS, lg.writer_pid) == min(19, me + 3)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == me
    lg.close()


def test_inspector_cli(tmp_path, capsys):
    from device.logging.__main__ import main

    path = tmp_path / "cli.mcap"
    with McapLogger(path) as lg:
        for i in range(3):
            lg.log("/action", i + 1, {"sample_id": i, "raw": 0.1, "command": 0.1})
    assert main([str(path), "--print", "1"]) == 0
    out = capsys.readouterr().out
    assert '"topic": "/action"' in out and "complete" in out and "/action" in out.splitlines()[-2]
    assert "0 dropped, 0 unencodable, writer failure: None" in out
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-40])
    assert main([str(cut)]) == 2
    assert "TRUNCATED" in capsys.readouterr().out
    assert main([str(tmp_path / "none.mcap")]) == 1


def test_a_stalled_writer_spills_in_order_and_catches_up(tmp_path):
    """The writer process stopped (SIGSTOP) while the producer logs: the pipe fills, the records wait in
    the spill queue, nothing blocks; resumed, the writer gets every record, in order."""
    import os
    import signal

    path = tmp_path / "spill.mcap"
    lg = McapLogger(path, pipe_bytes=4096)
    os.kill(lg.writer_pid, signal.SIGSTOP)
    try:
        t0 = time.perf_counter()
        for i in range(3000):
            assert lg.log_cycle(i + 1, [("/timing", i, 1.0, 2.0, False), ("/can/rx", 0x101, bytes(8), None)])
        assert time.perf_counter() - t0 < 30   # (never waited for the stopped writer)
        st = lg.stats()
        assert st.pipe_full >= 1 and st.spill_max > 4096 and st.in_flight > 0
    finally:
        os.kill(lg.writer_pid, signal.SIGCONT)
    st = lg.close()
    assert st.writer_failed is None and sum(st.dropped.values()) == 0
    cycles = [m["cycle"] for t, _, m in read_log(path) if t == "/timing"]
    assert cycles == list(range(3000))


def test_paced_records_keep_their_order(tmp_path):
    """In a paced loop `log_cycle` only puts its record aside; `write_window` (or any other call) writes
    it, so the file order is still the call order."""
    path = tmp_path / "paced.mcap"
    lg = McapLogger(path)
    lg.write_window(time.monotonic_ns() + 10**9)   # as Controller.run() after a step
    lg.log_cycle(10, [("/timing", 0, 1.0, 2.0, False)])
    lg.log("/safety/state", 11, {"state": "FAULT", "reason": "x"})   # written after the record above
    lg.log_cycle(12, [("/timing", 1, 1.0, 2.0, False)])
    assert lg.counts()["/timing"] == 2
    lg.log_cycle(13, [("/timing", 2, 1.0, 2.0, False)])
    lg.write_window(None)
    lg.log_cycle(14, [("/timing", 3, 1.0, 2.0, False)])
    lg.close()
    got = [(t, ts) for t, ts, _ in read_log(path)]
    assert got == [("/timing", 10), ("/safety/state", 11), ("/timing", 12), ("/timing", 13), ("/timing", 14)]


def test_a_writer_that_dies_is_a_failure_the_loop_sees(tmp_path):
    """The writer process killed under a running logger: `failure` says so (the loop then latches the
    safe state), and nothing more is accepted."""
    import os
    import signal

    lg = McapLogger(tmp_path / "dead.mcap")
    assert lg.log_cycle(1, [("/timing", 0, 1.0, 2.0, False)]) and lg.failure is None
    os.kill(lg.writer_pid, signal.SIGKILL)
    deadline = time.monotonic() + 10
    while lg.failure is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert lg.failure is not None and "log writer process" in lg.failure
    assert not lg.log_cycle(2, [("/timing", 1, 1.0, 2.0, False)])
    assert not lg.log("/timing", 3, {"cycle": 2, "period_error_us": 0, "compute_us": 0, "overrun": False})
    st = lg.close()
    assert st.writer_failed is not None and st.dropped["/timing"] == 2
