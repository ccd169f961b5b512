"""Sample assembly (consistency by sample id), SI conversion through the real codec, and the
8-element observation with its fill rules (INTERFACES.md §3, §6)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from device.calibration import Calibration, ChannelCalibration, FsrCalibration
from device.config import SensorConfig
from device.observation import (
    OBSERVATION_NAMES,
    LowPassDifferentiator,
    ObservationBuilder,
    Sample,
    SampleAssembler,
    StrideTracker,
    sample_to_si,
    sensor_model_for,
)
from device.protocol import load_contract

REQ = ("ENCODER", "LOADCELL", "FT_CUFF", "FSR_RIGHT")
CODEC = load_contract()


def frames_for(angle: float, heel_code: int, fore_code: int, force: float = 10.0, sid: int = 0,
               left: tuple[int, int] | None = None) -> dict[str, dict[str, float]]:
    """Decoded frames of one sample, produced by encoding and decoding through the real codec."""
    raw = {
        "ENCODER": {"EncCount": angle},
        "LOADCELL": {"LcCode": force},
        "FT_CUFF": {"FxCode": 1.5, "FyCode": -2.0, "MzCode": 0.3},
        "FSR_RIGHT": {"HeelCode": heel_code, "ForeCode": fore_code},
    }
    if left is not None:
        raw["FSR_LEFT"] = {"HeelCode": left[0], "ForeCode": left[1]}
    out = {}
    for name, sig in raw.items():
        dec = CODEC.decode(CODEC.frame_id(name), CODEC.encode(name, sig, counter=0, sample_id=sid))
        assert dec.sample_id == sid
        out[name] = dec.signals
    return out


def test_assembler_releases_only_complete_consistent_samples():
    asm = SampleAssembler(REQ, optional=("FSR_LEFT",))
    f = frames_for(0.1, 100, 200, sid=7)
    assert asm.add("ENCODER", 7, f["ENCODER"], 1) is None
    assert asm.add("LOADCELL", 7, f["LOADCELL"], 2) is None
    assert asm.add("FT_CUFF", 8, f["FT_CUFF"], 3) is None  # a frame of the next sample: not mixed in
    assert asm.add("FT_CUFF", 7, f["FT_CUFF"], 4) is None
    s = asm.add("FSR_RIGHT", 7, f["FSR_RIGHT"], 5)
    assert isinstance(s, Sample) and s.sample_id == 7 and s.t_ns == 5 and set(s.frames) == set(REQ)
    assert asm.add("ENCODER", 7, f["ENCODER"], 6) is None  # late duplicate of a used sample
    assert asm.stale_frames == 1
    assert asm.add("GYRO", 9, {}, 7) is None  # unknown names are ignored


def test_partial_samples_are_dropped_when_a_newer_one_completes():
    asm = SampleAssembler(REQ)
    for name in REQ[:3]:
        asm.add(name, 10, {}, 0)  # sample 10 never gets its FSR frame
    for name in REQ:
        s = asm.add(name, 11, {}, 0)
    assert s is not None and s.sample_id == 11
    assert asm.dropped_partial == 1
    assert asm.add("FSR_RIGHT", 10, {}, 0) is None  # now older than the newest used: stale


def test_sample_id_wraps_modulo_4096():
    asm = SampleAssembler(("ENCODER",))
    assert asm.add("ENCODER", 4094, {}, 0).sample_id == 4094
    assert asm.add("ENCODER", 4095, {}, 0).sample_id == 4095
    assert asm.add("ENCODER", 0, {}, 0).sample_id == 0  # wrapped: newer
    assert asm.add("ENCODER", 4095, {}, 0) is None  # older again
    assert asm.add("ENCODER", 1, {}, 0).sample_id == 1


def test_sample_to_si_uses_the_sensor_models():
    sensors = SensorConfig(fsr_f_half_n=600.0, loadcell_zero_code=1000)
    cal = Calibration(fsr=FsrCalibration(zero_heel_code=50, zero_fore_code=0))
    f = frames_for(0.2, heel_code=2048 + 50, fore_code=4095, force=12.0, left=(0, 1365))
    si = sample_to_si(Sample(0, 0, f), sensor_model_for(sensors, cal))
    assert si["orthosis_angle"] == pytest.approx(0.2, abs=2 * math.pi / 16384)
    assert si["cable_force"] == pytest.approx(12.0 - 1000 * 1e-4, abs=1e-3)
    assert (si["cuff_fx"], si["cuff_fy"], si["cuff_mz"]) == pytest.approx((1.5, -2.0, 0.3), abs=0.02)
    assert si["grf_r_heel"] == pytest.approx(600.0 * 2048 / 2047)  # zero code removed, then inverse law
    assert si["grf_r_fore"] == pytest.approx(600.0 * 4094 / 1)  # saturated code clipped to 4094
    assert si["grf_l_fore"] == pytest.approx(600.0 * 1365 / 2730)
    assert si["grf_r_total"] == pytest.approx(si["grf_r_heel"] + si["grf_r_fore"])


def fsr_code(force: float) -> int:
    return int(round(4095 * force / (force + 600.0)))


def test_observation_fill_rules_calibration_and_bw():
    bw = 700.0
    cal = Calibration(
        body_weight_n=bw,
        channels={"ankle_angle_r": ChannelCalibration(scale=1.1, offset=0.02),
                  "grf_r_vertical": ChannelCalibration(scale=0.9, offset=0.0)},
    )
    b = ObservationBuilder(SensorConfig(left_grf="zero"), cal)
    heel, fore = fsr_code(300.0), fsr_code(120.0)
    obs = b.update(Sample(0, 0, frames_for(0.1, heel, fore)))
    assert len(obs) == 8 and list(b.named()) == list(OBSERVATION_NAMES)
    angle = b.si["orthosis_angle"]
    grf = b.si["grf_r_total"] / bw
    assert grf == pytest.approx(420.0 / bw, rel=0.01)
    assert obs[0] == pytest.approx(1.1 * angle + 0.02)  # ankle = orthosis angle, calibrated
    assert obs[2] == pytest.approx(angle)  # orthosis angle, identity channel
    assert obs[1] == obs[3] == 0.0  # first sample: no velocity yet
    assert obs[4] == pytest.approx(0.9 * grf)
    assert obs[5] == obs[6] == obs[7] == 0.0  # horizontal 0, left zero by config


def test_left_fsr_mode():
    b = ObservationBuilder(SensorConfig(left_grf="fsr", required_frames=REQ + ("FSR_LEFT",)), Calibration())
    obs = b.update(Sample(0, 0, frames_for(0.0, 0, 0, left=(fsr_code(350.0), fsr_code(0.0)))))
    assert obs[6] == pytest.approx(350.0 / 706.3, rel=0.01)


def test_left_grf_mirrors_the_right_half_a_stride_earlier():
    stride, dt = 1.0, 0.002
    b = ObservationBuilder(SensorConfig(left_grf="mirror", default_stride_s=stride, mcu_rate_hz=500.0),
                           Calibration(body_weight_n=600.0))
    right, left = [], []
    for k in range(int(4 * stride / dt)):
        t = k * dt
        ph = t % stride
        force = 600.0 * math.sin(math.pi * ph / 0.6) if ph < 0.6 else 0.0
        obs = b.update(Sample(k % 4096, int(t * 1e9), frames_for(0.0, fsr_code(force), 0, sid=k % 4096)))
        right.append(obs[4])
        left.append(obs[6])
    right, left = np.array(right), np.array(left)
    lag = int(0.5 * stride / dt)
    tail = slice(int(2 * stride / dt), None)
    assert np.max(np.abs(left[tail] - np.roll(right, lag)[tail])) < 0.02
    assert b.stride.strides_seen >= 2 and b.stride.stride_s == pytest.approx(stride, abs=2 * dt)


def test_velocity_by_filtered_differentiation():
    f = LowPassDifferentiator(cutoff_hz=15.0)
    dt, w = 0.002, 2 * math.pi * 1.0
    v = [f.update(0.2 * math.sin(w * k * dt), dt) for k in range(3000)]
    # a 2nd-order Butterworth delays low frequencies by sqrt(2) / wc (15 ms at 15 Hz); beyond that
    # delay the derivative is exact within 2 % at 1 Hz (gait band)
    lag = math.sqrt(2) / (2 * math.pi * 15.0)
    true = [0.2 * w * math.cos(w * (k * dt - lag)) for k in range(3000)]
    err = np.array(v[1000:]) - np.array(true[1000:])
    assert np.max(np.abs(err)) < 0.02 * 0.2 * w
    rng = np.random.default_rng(0)  # encoder quantisation-like noise is strongly attenuated
    g = LowPassDifferentiator(cutoff_hz=15.0)
    noisy = [g.update(float(x), dt) for x in rng.normal(0.0, 4e-4, 3000)]
    raw = np.diff(rng.normal(0.0, 4e-4, 3000)) / dt
    assert np.std(noisy[100:]) < 0.2 * np.std(raw)


def test_velocity_filter_after_a_long_gap_restarts_on_the_sample_instead_of_integrating_it():
    """A gap of hours (a bus silence that stretched the sample clock) must not cost millions of sub-steps:
    beyond zeta * wc * dt = 40 the filter restarts at the new sample, where it would have settled anyway."""
    f = LowPassDifferentiator(cutoff_hz=15.0)
    g = LowPassDifferentiator(cutoff_hz=15.0)
    for k in range(200):
        u = 0.3 * math.sin(k * 0.01)
        f.update(u, 0.002)
        g.update(u, 0.002)
    gap = 40.0 / (math.sqrt(0.5) * 2 * math.pi * 15.0)  # the threshold: 0.60 s at 15 Hz
    g.update(0.1, 0.9 * gap)  # below it: integrated, and already settled on u
    assert abs(g.y - 0.1) < 1e-10 and abs(g.v) < 1e-8
    assert f.update(0.1, 3600.0) == 0.0 and (f.y, f.v) == (0.1, 0.0)  # an hour: immediate, restarted on u
    assert f.update(0.1, 0.002) == 0.0  # and it goes on from there


def test_stride_tracker():
    tr = StrideTracker(threshold_bw=0.2, default_stride_s=1.1)
    assert tr.stride_s == 1.1
    strikes = []
    for k in range(5000):
        t = k * 0.002
        ph = t % 1.2
        g = 1.0 if ph < 0.7 else 0.0
        if tr.update(t, g):
            strikes.append(t)
    assert np.allclose(np.diff(strikes), 1.2, atol=0.003)
    assert tr.stride_s == pytest.approx(1.2, abs=0.003)


def test_sample_clock_from_ids_when_samples_arrive_in_batches():
    # a 1 kHz MCU read by a 500 Hz loop: two samples per drain share one arrival time
    b = ObservationBuilder(SensorConfig(velocity_cutoff_hz=15.0), Calibration(), nominal_dt_s=0.002)
    w = 2 * math.pi * 1.0
    lag = math.sqrt(2) / (2 * math.pi * 15.0)
    errs = []
    for k in range(4000):
        t = k * 0.001
        arrival = (k // 2) * 2_000_000 + 1_500_000
        obs = b.update(Sample(k % 4096, arrival, frames_for(0.3 * math.sin(w * t), 0, 0, sid=k % 4096)))
        if k > 2000:
            errs.append(obs[3] - 0.3 * w * math.cos(w * (t - lag)))
    assert b.t_s == pytest.approx(3.999, abs=0.03)  # keeps real time (the first 20 ms use the nominal)
    assert np.max(np.abs(errs)) < 0.03 * 0.3 * w
