"""Playback plant and pneumatic actuator: real reference data, protocol conformance, dynamics."""

import math

import numpy as np
import pytest

from hil_sim.plant import (
    ActuatorParams,
    Plant,
    PlaybackParams,
    PneumaticActuator,
    ReferencePlaybackPlant,
    SensorTruth,
)


@pytest.fixture(scope="module")
def table():
    from hil_sim.plant import load_gait_table

    return load_gait_table(PlaybackParams())


def test_playback_implements_plant_protocol(table):
    plant = ReferencePlaybackPlant(table=table)
    assert isinstance(plant, Plant)
    plant.reset(seed=3)
    plant.step(10)
    tr = plant.truth()
    assert isinstance(tr, SensorTruth)
    assert tr.time == pytest.approx(10 * plant.dt)
    assert not tr.fallen


def test_gait_table_is_one_periodic_cycle_of_the_reference(table):
    assert 1.0 < table.period < 1.5                       # subject01 stride ~1.23 s
    assert table.ankle[0] == pytest.approx(table.ankle[-1], abs=1e-9)
    assert 500 < table.body_weight < 900                   # mean total vertical GRF, N
    # right foot loaded at heel strike (phase 0), unloaded in late swing
    assert table.grf_r[0, 1] > 10 and table.grf_r[int(0.85 * (table.ankle.size - 1)), 1] == 0.0
    # ankle range of a normal gait, a few tens of degrees
    assert 10 < np.degrees(np.ptp(table.ankle)) < 40


def test_heel_and_fore_split_sums_to_vertical(table):
    plant = ReferencePlaybackPlant(table=table)
    heel_first = None
    for k in range(2400):
        plant.step(1)
        tr = plant.truth()
        assert tr.grf_r_heel + tr.grf_r_fore == pytest.approx(tr.grf_r[1], abs=1e-6)
        assert tr.grf_l_heel + tr.grf_l_fore == pytest.approx(tr.grf_l[1], abs=1e-6)
        if k == 40:
            heel_first = tr.grf_r_heel > tr.grf_r_fore     # early stance loads the heel
    assert heel_first


def test_actuator_dead_time_then_first_order_rise():
    p = ActuatorParams(delay_s=0.08, time_constant_s=0.05, max_force_n=600.0, moment_arm_m=0.1)
    dt = 0.0005
    act = PneumaticActuator(p, dt)
    act.command(1.0)
    forces = []
    for _ in range(int(0.3 / dt)):
        act.step()
        forces.append(act.force)
    forces = np.array(forces)
    t = dt * (np.arange(forces.size) + 1)
    assert np.all(forces[t < 0.08 - 1e-9] == 0.0)          # nothing before the dead time
    i = np.searchsorted(t, 0.08 + 0.05)
    assert forces[i] / 600.0 == pytest.approx(1 - math.exp(-1), abs=0.02)
    assert act.torque == pytest.approx(-0.1 * act.force)  # plantarflexion negative
    act.vent()
    assert act.force == 0.0
    act.step()
    assert act.force == 0.0                                 # the delay line was emptied too


def test_actuator_rejects_nan_and_clips():
    act = PneumaticActuator(ActuatorParams(delay_s=0.0), 0.001)
    act.command(float("nan"))
    act.step()
    assert act.activation == 0.0
    act.command(7.0)
    for _ in range(2000):
        act.step()
    assert act.activation == pytest.approx(1.0, abs=1e-6)


def test_assist_reduces_the_weakness_deviation(table):
    """Plantarflexion assist during push-off pulls the ankle back toward the healthy reference."""
    def run(assist: bool) -> float:
        plant = ReferencePlaybackPlant(PlaybackParams(severity_pct=87.5, actuator=ActuatorParams(delay_s=0.0)),
                                       table=table)
        err = []
        for _ in range(int(2 * table.period / plant.dt)):
            phase = plant.truth().gait_phase
            plant.set_actuator_command(0.6 if assist and 0.3 < phase < 0.62 else 0.0)
            plant.step()
            tr = plant.truth()
            err.append(tr.ankle_angle_r - table.ankle_at_phase(tr.gait_phase))
        return float(np.sqrt(np.mean(np.square(err))))

    unassisted, assisted = run(False), run(True)
    assert unassisted > math.radians(1.0)
    assert assisted < 0.8 * unassisted


def test_healthy_plant_tracks_the_reference(table):
    plant = ReferencePlaybackPlant(PlaybackParams(severity_pct=0.0), table=table)
    plant.step(1000)
    tr = plant.truth()
    assert tr.ankle_angle_r == pytest.approx(float(table.ankle_at_phase(tr.gait_phase)), abs=1e-6)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="severity"):
        PlaybackParams(severity_pct=150)
    with pytest.raises(ValueError, match="dt"):
        PlaybackParams(dt=0.1)
    with pytest.raises(ValueError, match="positive"):
        ActuatorParams(max_force_n=-1)
