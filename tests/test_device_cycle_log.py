"""The per-period compact log record (`McapLogger.log_cycle`, `device.logging.cycle`) writes exactly
the messages the loop used to log one by one: same topics, fields and values, read back with mcap."""

from __future__ import annotations

import pytest
from test_device_loop import Rig, read_mcap
from test_device_support import make_policy_onnx

from device.logging import open_run_logger
from device.logging.cycle import expand_cycle, expand_event


class PlainLogger:
    """A logger with only `log` / `counts` / `close` (no `log_cycle`): the loop's fallback path."""

    def __init__(self, inner) -> None:
        self._inner = inner

    def log(self, topic, t_ns, message):
        return self._inner.log(topic, t_ns, message)

    def counts(self):
        return self._inner.counts()

    def close(self):
        return self._inner.close()


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory):
    return make_policy_onnx(tmp_path_factory.mktemp("policy") / "tiny.onnx")


def _run(policy_path, tmp, plain: bool, n: int = 700):
    rig = Rig(policy_path, tmp)
    path = tmp / ("plain.mcap" if plain else "cycle.mcap")
    lg = open_run_logger(path)
    rig.ctl.logger = PlainLogger(lg) if plain else lg
    assert (rig.ctl._log_cycle is None) == plain
    try:
        rig.step(n)
        rig.panel.send(__import__("can").Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False))
        rig.step(5)  # a foreign frame: logged with its error text
        summary = rig.ctl.finish()
    finally:
        rig.close()
    return read_mcap(path), summary, lg


def test_cycle_records_and_one_by_one_logging_write_the_same_messages(policy_path, tmp_path):
    cyc, s_cyc, lg = _run(policy_path, tmp_path, plain=False)
    ref, s_ref, _ = _run(policy_path, tmp_path, plain=True)
    for topic in ("/can/rx", "/can/tx", "/sensors", "/observation", "/action", "/safety/state"):
        assert cyc.get(topic), topic
        assert cyc[topic] == ref[topic], topic
    assert s_cyc.frames_received == s_cyc.frames_logged == len(cyc["/can/rx"])
    assert lg.counts()["/can/rx"] == len(cyc["/can/rx"]) and lg.counts()["/action"] == len(cyc["/action"])
    assert any(m["error"] and "foreign" in m["error"] for m in cyc["/can/rx"])
    # the field sets the loop logged one message at a time before the compact records
    keys = {"/can/rx": {"t_mono", "id", "data", "ok", "error"}, "/can/tx": {"t_mono", "id", "data"},
            "/observation": {"t_mono", "sample_id", "values", "names", "policy_input"},
            "/action": {"t_mono", "sample_id", "raw", "command", "valve", "state", "policy_evaluated"}}
    for topic, want in keys.items():
        assert all(set(m) == want for m in cyc[topic]), topic
    assert all(len(m["data"]) == 16 and int(m["data"], 16) >= 0 for m in cyc["/can/tx"])
    obs = cyc["/observation"][-1]
    assert len(obs["values"]) == len(obs["names"]) == len(obs["policy_input"]) == 8
    assert {"t_mono", "sample_id", "orthosis_angle", "grf_r_total"} <= set(cyc["/sensors"][-1])


def test_log_cycle_counts_and_drops_per_topic(tmp_path):
    lg = open_run_logger(tmp_path / "x.mcap")
    ev = [("/can/rx", 0x101, b"\x00" * 8, None), ("/can/tx", 0x200, b"\x01" * 8, None),
          ("/timing", 3, 1.5, 20.0, False)]
    assert lg.log_cycle(1_000, ev)
    lg.close()
    assert not lg.log_cycle(2_000, list(ev))  # closed: refused, counted per topic
    st = lg.stats()
    assert st.accepted["/can/rx"] == 1 and st.accepted["/timing"] == 1
    assert st.dropped["/can/rx"] == 1 and st.dropped["/can/tx"] == 1
    msgs = read_mcap(tmp_path / "x.mcap")
    assert msgs["/can/rx"] == [{"t_mono": 1000, "id": 0x101, "data": "00" * 8, "ok": True, "error": None}]
    assert msgs["/timing"] == [{"t_mono": 1000, "cycle": 3, "period_error_us": 1.5, "compute_us": 20.0,
                                "overrun": False}]


def test_expand_rejects_an_unknown_event_with_a_message():
    with pytest.raises(ValueError, match="device.logging.cycle"):
        expand_event(1, ("/nope", 1))
    assert [t for t, _, _ in expand_cycle(5, [("/can/tx", 1, b"\x02", "bus off")])] == ["/can/tx"]
    assert next(expand_cycle(5, [("/can/tx", 1, b"\x02", "bus off")]))[2]["error"] == "bus off"
