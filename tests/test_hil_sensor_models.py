"""Sensor models: codes round-trip through the real CAN codec to the nominal SI values."""

import dataclasses
import math

import pytest

from device.protocol import load_contract
from hil_sim.plant import ReferencePlaybackPlant
from hil_sim.sensor_models import (
    EncoderModel,
    FsrModel,
    SensorModels,
    SensorSuite,
    fsr_force,
    saturate_signed,
)


@pytest.fixture(scope="module")
def db():
    return load_contract()


@pytest.fixture(scope="module")
def truth():
    plant = ReferencePlaybackPlant()
    plant.set_actuator_command(0.7)
    plant.step(int(0.5 / plant.dt))
    return plant.truth()


def test_noise_free_codes_decode_to_truth(db, truth):
    raw = SensorSuite(SensorModels(), seed=0).sample(truth)
    decoded = {}
    for name, codes in raw.frames.items():
        data = db.encode_raw(name, codes, counter=0, sample_id=5)
        dec = db.decode(db.frame_id(name), data)
        assert dec.sample_id == 5
        decoded[name] = dec.signals
    lsb = 2 * math.pi / 16384
    assert decoded["ENCODER"]["EncCount"] == pytest.approx(truth.orthosis_angle, abs=lsb / 2 + 1e-12)
    assert decoded["LOADCELL"]["LcCode"] == pytest.approx(truth.cable_force, abs=1e-4)
    assert truth.cable_force > 50
    assert decoded["FT_CUFF"]["FxCode"] == pytest.approx(truth.cuff_fx, abs=0.05 + 1e-9)
    assert decoded["FT_CUFF"]["FyCode"] == pytest.approx(truth.cuff_fy, abs=0.05 + 1e-9)
    assert decoded["FT_CUFF"]["MzCode"] == pytest.approx(truth.cuff_mz, abs=0.01 + 1e-9)
    heel = fsr_force(decoded["FSR_RIGHT"]["HeelCode"])
    fore = fsr_force(decoded["FSR_RIGHT"]["ForeCode"])
    # the saturating law loses resolution at high load: compare within one code's worth of force
    assert heel + fore == pytest.approx(truth.grf_r[1], rel=0.02, abs=2.0)


def test_fsr_law_and_inverse():
    m = FsrModel(f_half_n=600.0)
    assert m.code(0.0) == 0
    assert m.code(600.0) == round(4095 / 2)
    assert m.code(1e9) == 4095
    for f in (10.0, 200.0, 800.0):
        assert fsr_force(m.code(f)) == pytest.approx(f, rel=0.01)
    assert math.isfinite(fsr_force(4095))          # clipped to 4094, never a division by zero


def test_codes_saturate_at_field_width():
    assert saturate_signed(1e12, 16) == 32767
    assert saturate_signed(-1e12, 16) == -32768
    assert saturate_signed(float("nan"), 12) == -2048
    assert EncoderModel().code(100.0) == 32767


def test_true_parameters_differ_from_nominal(truth):
    nominal = SensorSuite(SensorModels(), seed=0).sample(truth).frames
    biased = SensorModels(encoder=EncoderModel(offset_rad=0.05))
    shifted = SensorSuite(biased, seed=0).sample(truth).frames
    assert shifted["ENCODER"]["EncCount"] - nominal["ENCODER"]["EncCount"] == pytest.approx(0.05 / (2 * math.pi / 16384), abs=1)


def test_seeded_noise_is_reproducible(truth):
    models = SensorModels.from_dict({"encoder": {"noise_counts": 3.0}, "fsr_heel": {"noise_codes": 5.0}})
    a = [SensorSuite(models, seed=7).sample(truth).frames for _ in range(1)]
    b = [SensorSuite(models, seed=7).sample(truth).frames for _ in range(1)]
    c = [SensorSuite(models, seed=8).sample(truth).frames for _ in range(1)]
    assert a == b
    assert a != c


def test_from_dict_rejects_typos_and_bad_values():
    with pytest.raises(ValueError, match="unknown parameter"):
        SensorModels.from_dict({"encoder": {"noise": 1}})
    with pytest.raises(ValueError, match="unknown sensor model"):
        SensorModels.from_dict({"gyro": {}})
    with pytest.raises(ValueError, match="fsr_left"):
        SensorModels.from_dict({"fsr_left": "yes"})
    m = SensorModels.from_dict({"fsr_left": False})
    assert "FSR_LEFT" not in SensorSuite(m).sample(dataclasses.replace(
        ReferencePlaybackPlant().truth())).frames
