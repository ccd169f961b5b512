"""Real-time pacing: the MCU thread on wall-clock deadlines with the device's own paced loop."""

import time

import pytest

from hil_sim.pacing import PhysicsClock
from hil_sim.plant import PlaybackParams, ReferencePlaybackPlant


def test_physics_steps_follow_time_whatever_the_ratio():
    fine = ReferencePlaybackPlant(PlaybackParams(dt=0.0005))
    coarse = ReferencePlaybackPlant(PlaybackParams(dt=0.0025), table=fine.table)
    cf, cc = PhysicsClock(fine), PhysicsClock(coarse)
    steps = []
    for k in range(1, 11):                       # 1 kHz samples
        t = k * 0.001
        cf.advance_to(t)
        steps.append(cc.advance_to(t))
    assert fine.time == pytest.approx(0.010)
    assert steps == [0, 0, 1, 0, 1, 0, 0, 1, 0, 1]   # the last whole 2.5 ms step before each sample
    assert coarse.time == pytest.approx(0.010)


def test_realtime_demo_pass_runs_on_the_wall_clock():
    from hil_sim.demo import _peek_device_config, load_hil_config, resolve_policy, run_pass

    hil = load_hil_config()
    t0 = time.perf_counter()
    r = run_pass("rt", duration_s=1.0, hil=hil, severity_pct=87.5,
                 policy_path=resolve_policy(None, _peek_device_config())[0], faults=[], mode="realtime",
                 plant_kind="playback", assist=True, log_path=None, seed=0)
    wall = time.perf_counter() - t0
    assert wall >= 1.0                               # paced, not as fast as possible
    mt = r.device_summary["mcu_timing"]
    assert mt["achieved_rate_hz"] == pytest.approx(hil.mcu.rate_hz, rel=0.1)
    assert r.device_summary["frames_received"] > 0.8 * 5 * hil.mcu.rate_hz
    assert any(t["to"] == "RUNNING" for t in r.transitions)
    assert r.mcu.latencies_ns and min(r.mcu.latencies_ns) > 0
