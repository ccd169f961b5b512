"""The loop's fast paths give exactly what the reference paths give: the bound SI converter vs
`sample_to_si`, the counting `SampleAssembler` vs the subset rule it replaced, the positional encoders
vs the dict encoders, the virtual-bus send vs `VirtualBus.send` (a blocked receiver wakes up), and
`Controller.dry_run` (`realtime.warm_spin`) and `Controller.warm_policy` (`realtime.warm_policy`) change
nothing the loop sends, logs or decides, and the paced loop warms the policy exactly before the periods that
evaluate it."""

from __future__ import annotations

import random
import threading
import uuid
from pathlib import Path

import can
import pytest
from test_device_loop import Rig, read_mcap
from test_device_support import make_policy_onnx

from device.busio import make_send
from device.observation import SAMPLE_ID_MOD, Sample, SampleAssembler, make_si_converter, sample_to_si
from device.protocol import FrameError, load_contract
from device.safety import State
from device.sensors import SensorModelConfig


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory) -> Path:
    return make_policy_onnx(tmp_path_factory.mktemp("policy") / "tiny.onnx")


def _frames(rng: random.Random, optional: bool) -> dict:
    f = {"ENCODER": {"EncCount": rng.uniform(-1.5, 1.5)},
         "FSR_RIGHT": {"HeelCode": rng.randrange(-20, 4200), "ForeCode": float(rng.randrange(0, 4096))}}
    if optional:
        f["LOADCELL"] = {"LcCode": rng.uniform(-500, 900)}
        f["FT_CUFF"] = {"FxCode": rng.uniform(-800, 800), "FyCode": rng.uniform(-800, 800), "MzCode": rng.uniform(-40, 40)}
        f["FSR_LEFT"] = {"HeelCode": rng.randrange(0, 4096), "ForeCode": rng.randrange(0, 4096)}
    return f


def test_the_bound_si_converter_equals_sample_to_si_bit_for_bit():
    rng = random.Random(7)
    models = [SensorModelConfig(),
              SensorModelConfig(encoder_counts_per_rev=4096, encoder_zero_rad=0.05, encoder_sign=-1,
                                loadcell_n_per_code=2.5e-4, loadcell_zero_code=120, ft_bias_fx_n=1.5,
                                ft_bias_fy_n=-2.0, ft_bias_mz_nm=0.3, fsr_f_half_n=450.0,
                                fsr_zero_heel_code=37, fsr_zero_fore_code=12)]
    for model in models:
        conv = make_si_converter(model)
        for i in range(3000):
            f = _frames(rng, optional=i % 3 != 0)
            ref = sample_to_si(Sample(0, 0, f), model)
            got = conv(f)
            assert list(got) == list(ref) and got == ref  # same keys, same order, same floats


def _reference_add(state: dict, required: frozenset, accepted: frozenset, name: str, sid: int):
    """The assembler rule before the counting rewrite (subset test), as the reference."""
    def older(a, b):
        d = (b - a) % SAMPLE_ID_MOD
        return 0 < d < SAMPLE_ID_MOD // 2

    if name not in accepted:
        return None
    last = state["last"]
    if last is not None and (sid == last or older(sid, last)):
        state["stale"] += 1
        return None
    pend = state["pending"]
    frames = pend.get(sid)
    if frames is None:
        if len(pend) >= 8:
            del pend[next(iter(pend))]
            state["dropped"] += 1
        frames = pend[sid] = {}
    frames[name] = True
    if not required.issubset(frames):
        return None
    del pend[sid]
    for s in [s for s in pend if older(s, sid)]:
        del pend[s]
        state["dropped"] += 1
    state["last"] = sid
    return sid


def test_the_counting_assembler_decides_like_the_subset_rule():
    rng = random.Random(3)
    req = ("ENCODER", "LOADCELL", "FT_CUFF", "FSR_RIGHT")
    names = list(req) + ["FSR_LEFT", "MCU_STATUS"]
    for _ in range(40):
        asm = SampleAssembler(req, optional=("FSR_LEFT",))
        ref = {"last": None, "pending": {}, "stale": 0, "dropped": 0}
        sid = rng.randrange(SAMPLE_ID_MOD)
        for _ in range(600):
            # mostly in order, with duplicates, losses, reordering, jumps and wrap-around
            r = rng.random()
            if r < 0.05:
                sid = (sid + rng.randrange(1, 3000)) % SAMPLE_ID_MOD
            elif r < 0.4:
                sid = (sid + 1) % SAMPLE_ID_MOD
            elif r < 0.45:
                sid = (sid - rng.randrange(1, 4)) % SAMPLE_ID_MOD
            name = rng.choice(names)
            got = asm.add(name, sid, {"x": 1.0}, 0)
            want = _reference_add(ref, frozenset(req), frozenset(req) | {"FSR_LEFT"}, name, sid)
            assert (None if got is None else got.sample_id) == want
            if got is not None:
                assert set(req) <= set(got.frames)
        assert (asm.stale_frames, asm.dropped_partial, asm.last_id) == (ref["stale"], ref["dropped"], ref["last"])


def test_positional_encoders_equal_the_dict_encoders_and_fail_alike():
    db = load_contract()
    rng = random.Random(11)
    for frame in db.frames:
        payload = [s for s in frame.signals if s.start >= 24]
        enc, args = db.encoder(frame.name), db.encoder_args(frame.name)
        for _ in range(300):
            vals = []
            for s in payload:
                lo, hi = s.encode_limits
                vals.append(rng.randint(lo, hi) * s.factor + s.offset)
            c, sid = rng.randrange(16), rng.randrange(4096)
            assert args(*vals, c, sid) == enc(dict(zip([s.name for s in payload], vals)), c, sid)
        zeros = [0.0] * len(payload)
        with pytest.raises(FrameError):
            args(float("nan"), *zeros[1:], 0, 0)
        with pytest.raises(FrameError):
            args(*zeros, 16, 0)  # counter out of 0..15


def test_the_virtual_send_wakes_a_receiver_blocked_in_recv():
    ch = f"fast-{uuid.uuid4().hex}"
    a, b = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    try:
        got = []
        t = threading.Thread(target=lambda: got.append(b.recv(timeout=10.0)))
        t.start()
        threading.Event().wait(0.2)  # b is now waiting inside recv
        make_send(a)(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        t.join(5.0)
        assert not t.is_alive() and got[0].arbitration_id == 0x123 and bytes(got[0].data) == b"\x01\x02"
    finally:
        a.shutdown()
        b.shutdown()


def test_dry_runs_change_nothing_the_loop_sends_logs_or_decides(policy_path, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    plain = Rig(policy_path, tmp_path / "a", log=True)
    warmed = Rig(policy_path, tmp_path / "b", log=True)
    try:
        orig = warmed.ctl.step

        def step_with_dry_runs(now_ns, deadline_ns=None):
            for _ in range(3):
                warmed.ctl.dry_run()
            return orig(now_ns, deadline_ns)

        warmed.ctl.step = step_with_dry_runs
        for rig in (plain, warmed):
            rig.step(900)
        assert plain.outputs == warmed.outputs
        assert plain.ctl.safety.state is State.RUNNING and plain.ctl.policy_evaluations > 300
        assert plain.mcu.commands == warmed.mcu.commands
        sa, sb = plain.ctl.finish(), warmed.ctl.finish()
        assert (sa.frames_received, sa.frames_sent, sa.samples) == (sb.frames_received, sb.frames_sent, sb.samples)
        la, lb = read_mcap(plain.log_path), read_mcap(warmed.log_path)
        for topic in ("/can/tx", "/action", "/observation", "/sensors", "/safety/state"):
            assert la[topic] == lb[topic], topic
    finally:
        plain.close()
        warmed.close()


def test_the_paced_loop_with_warm_spin_runs_and_stays_on_its_deadlines(policy_path, tmp_path):
    rig = Rig(policy_path, tmp_path, realtime={"warm_spin": True, "spin_us": 1000.0})
    try:
        ctl = rig.ctl
        calls = [0]
        orig = ctl.dry_run

        def counted():
            calls[0] += 1
            orig()

        ctl.dry_run = counted
        rig.mcu.step(0.0)
        t0 = [None]

        def mcu_after(deadline_ns):
            t0[0] = deadline_ns if t0[0] is None else t0[0]
            rig.mcu.step((deadline_ns - t0[0]) * 1e-9 + rig.dt)

        summary = ctl.run(cycles=600, after_step=mcu_after)
        assert summary.samples > 500 and ctl.policy_evaluations > 200
        # dry runs filled the spins (not every one: a thread that wakes late under load has no spin left)
        assert calls[0] > 0
        assert summary.timing.cycles >= 600
    finally:
        rig.close()


def test_policy_warm_ups_change_nothing_the_loop_sends_logs_or_decides(policy_path, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    plain = Rig(policy_path, tmp_path / "a", log=True)
    warmed = Rig(policy_path, tmp_path / "b", log=True)
    try:
        orig = warmed.ctl.step

        def step_with_warm_ups(now_ns, deadline_ns=None):
            warmed.ctl.warm_policy()
            warmed.ctl.warm_policy()
            return orig(now_ns, deadline_ns)

        warmed.ctl.step = step_with_warm_ups
        for rig in (plain, warmed):
            rig.step(900)
        assert plain.outputs == warmed.outputs
        assert plain.ctl.safety.state is State.RUNNING and plain.ctl.policy_evaluations > 300
        assert plain.ctl.policy_evaluations == warmed.ctl.policy_evaluations
        assert plain.mcu.commands == warmed.mcu.commands
        plain.ctl.finish()
        warmed.ctl.finish()
        la, lb = read_mcap(plain.log_path), read_mcap(warmed.log_path)
        for topic in ("/can/tx", "/action", "/observation", "/sensors", "/safety/state"):
            assert la[topic] == lb[topic], topic
    finally:
        plain.close()
        warmed.close()


@pytest.mark.parametrize("rate_hz", [500.0, 1000.0])
def test_the_paced_loop_warms_the_policy_just_before_the_periods_that_evaluate_it(policy_path, tmp_path, rate_hz):
    rig = Rig(policy_path, tmp_path, rate_hz=rate_hz, realtime={"warm_policy": True})
    try:
        ctl = rig.ctl
        warmed_at: list[int] = []
        evaluated_at: list[int] = []
        orig_warm, orig_run = ctl.warm_policy, ctl._run_policy

        def warm():
            warmed_at.append(ctl.cycle)
            orig_warm()

        def run(inp):
            evaluated_at.append(ctl.cycle)
            orig_run(inp)

        ctl.warm_policy, ctl._run_policy = warm, run
        rig.mcu.step(0.0)
        t0 = [None]

        def mcu_after(deadline_ns):
            t0[0] = deadline_ns if t0[0] is None else t0[0]
            rig.mcu.step((deadline_ns - t0[0]) * 1e-9 + rig.dt)

        summary = ctl.run(cycles=500, after_step=mcu_after)
        assert summary.samples > 400 and len(evaluated_at) > 80
        # every evaluation was warmed in the spin just before it, and nothing else was
        assert set(evaluated_at) <= set(warmed_at)
        assert len(warmed_at) <= len(evaluated_at) + 2
    finally:
        rig.close()
