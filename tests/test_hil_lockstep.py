"""The real device controller against the simulator in lockstep: determinism and frame accounting."""

import json

import pytest
from mcap.reader import make_reader

from hil_sim.demo import _peek_device_config, load_hil_config, resolve_policy, run_pass


@pytest.fixture(scope="module")
def hil():
    return load_hil_config()


@pytest.fixture(scope="module")
def policy_path():
    return resolve_policy(None, _peek_device_config())[0]


def _pass(tmp_path, hil, policy_path, seed, name="run", duration=1.2, faults=(), plant="playback"):
    return run_pass(name, duration_s=duration, hil=hil, severity_pct=87.5, policy_path=policy_path,
                    faults=list(faults), mode="lockstep", plant_kind=plant, assist=True,
                    log_path=tmp_path / f"{name}.mcap", seed=seed)


def _messages(path):
    """(topic, log_time, decoded JSON) for every message, read back with the mcap library."""
    out = []
    with open(path, "rb") as fh:
        for _schema, channel, msg in make_reader(fh).iter_messages(log_time_order=False):
            out.append((channel.topic, msg.log_time, json.loads(msg.data)))
    return out


def _without_wall_clock(msgs):
    """Drop fields measured on the wall clock (none expected in lockstep, but the summary carries
    timing statistics when a logger adds them)."""
    return [(topic, t, m) for topic, t, m in msgs if topic != "/run/summary"]


def test_same_seed_gives_identical_device_logs(tmp_path, hil, policy_path):
    a = _pass(tmp_path, hil, policy_path, seed=11, name="a")
    b = _pass(tmp_path, hil, policy_path, seed=11, name="b")
    c = _pass(tmp_path, hil, policy_path, seed=12, name="c")
    ma, mb, mc = (_without_wall_clock(_messages(r.log_path)) for r in (a, b, c))
    topics = {m[0] for m in ma}
    assert {"/can/rx", "/can/tx", "/sensors", "/observation", "/action"} <= topics
    assert len(ma) > 3000
    assert ma == mb
    assert ma != mc                        # the seed reaches the log (sensor noise): the check can fail
    assert a.device_summary["final_state"] == "ARMED", a.transitions


def test_frames_sent_equal_received_equal_logged(tmp_path, hil, policy_path):
    r = _pass(tmp_path, hil, policy_path, seed=0, duration=1.0)
    sent = r.mcu.stats.frames_sent
    assert sent > 5000
    assert r.device_summary["frames_received"] == sent
    assert r.device_summary["frames_logged"] == sent
    assert r.device_summary["e2e_errors"] == 0
    # and the other direction: everything the device sent reached the MCU
    assert r.mcu.stats.frames_received == r.device_summary["frames_sent"]
    assert r.mcu.stats.rx_bad == 0 and r.mcu.stats.rx_repeated == 0
    assert r.mcu.stats.commands_applied > 0


def test_same_seed_gives_identical_device_logs_with_the_mujoco_plant(tmp_path, hil, policy_path):
    """`make demo`'s plant (MuJoCo human + orthosis, compiled contact pass): same seed, same MCAP."""
    a = _pass(tmp_path, hil, policy_path, seed=5, name="ma", duration=0.8, plant="mujoco")
    b = _pass(tmp_path, hil, policy_path, seed=5, name="mb", duration=0.8, plant="mujoco")
    c = _pass(tmp_path, hil, policy_path, seed=6, name="mc", duration=0.8, plant="mujoco")
    assert "mujoco" in a.plant_name.lower(), a.plant_name
    ma, mb, mc = (_without_wall_clock(_messages(r.log_path)) for r in (a, b, c))
    assert len(ma) > 2000
    assert ma == mb
    assert ma != mc
