"""hil_sim.balance_driver: contact-event phase machine, torque -> activation mapping, the foot-fixed
pelvis Jacobian, and (slow) 30 s of contact stability on the HIL plant with the orthosis on."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from hil_sim.balance_driver import (
    LEFT,
    RIGHT,
    TORQUE_WALKER_GAINS,
    BalanceDriver,
    ContactPhase,
    torques_to_activations,
)
from hil_sim.model import ModelVariant
from hil_sim.physics_plant import MujocoPlant


@pytest.fixture(scope="module")
def plant_and_driver():
    probe = MujocoPlant(ModelVariant())
    drv = BalanceDriver(probe.model)
    plant = MujocoPlant(ModelVariant(), driver=drv)
    return plant, drv


# ----------------------------------------------------------------------------- phase machine
def test_contact_phase_switches_on_heel_strike_only_after_min_step():
    ph = ContactPhase((0.0, 0.6), period=1.2, touchdown_bw=0.1, liftoff_bw=0.02, min_step=0.75, max_stretch=1.25)
    assert ph.stance == RIGHT
    assert ph.update(0.1, 1.0, 0.0) == pytest.approx(0.1)          # left lifted
    # an early touchdown (toe scuff) before 0.75 * 0.6 s is ignored
    assert ph.update(0.2, 0.8, 0.5) == pytest.approx(0.2)
    assert ph.stance == RIGHT
    ph.update(0.3, 1.0, 0.0)
    # a heel strike after 0.45 s: left stance, reference time restarts at the left heel strike (0.6)
    assert ph.update(0.5, 0.9, 0.3) == pytest.approx(0.6)
    assert ph.stance == LEFT and ph.strikes == 1
    assert ph.update(0.6, 0.0, 1.0) == pytest.approx(0.7)
    # a long step: the reference time is held at 1.25 x the reference step (0.6 + 0.75)
    assert ph.update(5.0, 0.0, 1.0) == pytest.approx((0.6 + 1.25 * 0.6) % 1.2)
    # the right foot must lift before its touchdown counts
    ph2 = ContactPhase((0.0, 0.6), period=1.2)
    ph2.update(0.0, 1.0, 0.5)
    ph2.update(0.55, 1.0, 0.5)
    assert ph2.stance == RIGHT


def test_contact_phase_sync_scales_the_jump_at_heel_strike():
    """sync 1: the reference time jumps to the strike (0.6); 0: it runs on with the clock; 0.5: half way.
    The stance leg switches in every case, and the next strike needs min_step of the reference step
    measured from where the reference time now is."""
    got = {}
    for sync in (1.0, 0.5, 0.0):
        ph = ContactPhase((0.0, 0.6), period=1.2, min_step=0.75, sync=sync)
        ph.update(0.1, 1.0, 0.0)                               # left lifted
        got[sync] = ph.update(0.5, 0.9, 0.3)                   # left heel strike at t 0.5 (reference 0.5)
        assert ph.stance == LEFT and ph.strikes == 1
    assert got[1.0] == pytest.approx(0.6)
    assert got[0.0] == pytest.approx(0.5)
    assert got[0.5] == pytest.approx(0.55)
    ph = ContactPhase((0.0, 0.6), period=1.2, min_step=0.75, sync=0.0)
    ph.update(0.1, 1.0, 0.0)
    ph.update(0.5, 0.9, 0.3)                                   # left stance, reference 0.5 (0.1 before 0.6)
    ph.update(0.7, 0.0, 1.0)                                   # right lifted
    ph.update(0.95, 0.5, 1.0)                                  # 0.45 s on, elapsed from 0.6 only 0.35 < 0.45
    assert ph.stance == LEFT
    with pytest.raises(ValueError, match="sync"):
        ContactPhase((0.0, 0.6), period=1.2, sync=1.5)


# ----------------------------------------------------------------------------- static optimisation
def test_torque_to_activation_reproduces_unsaturated_torque(plant_and_driver):
    plant, drv = plant_and_driver
    plant.reset()
    m, d = plant.model, plant.data
    mujoco.mj_forward(m, d)
    tpa, passive = drv._muscle_matrix(m, d)
    assert tpa.shape == (6, 18) and np.abs(tpa).max() > 10.0
    rng = np.random.default_rng(0)
    a_true = rng.uniform(0.1, 0.4, 18)
    tau = tpa @ a_true + passive
    lo, hi = np.full(18, 0.01), np.ones(18)
    a, r = torques_to_activations(tau, tpa, passive, lo, hi, effort_weight=1e-6, iterations=3000)
    assert np.all(a >= lo - 1e-12) and np.all(a <= hi + 1e-12)
    np.testing.assert_allclose(tpa @ a + passive, tau, atol=0.5)      # N*m
    assert np.allclose(r, 0.0)


def test_torque_to_activation_saturates_and_uses_reserves(plant_and_driver):
    plant, drv = plant_and_driver
    plant.reset()
    mujoco.mj_forward(plant.model, plant.data)
    tpa, passive = drv._muscle_matrix(plant.model, plant.data)
    tau = np.full(6, 5000.0)                                            # far beyond the muscles
    lo, hi = np.full(18, 0.01), np.ones(18)
    a, r = torques_to_activations(tau, tpa, passive, lo, hi, reserve_limit=50.0, iterations=400)
    assert np.all(r <= 50.0 + 1e-9) and np.all(r > 40.0)               # reserves at their bound
    assert np.linalg.norm(tpa @ a + passive + r - tau) < np.linalg.norm(passive - tau)


# ----------------------------------------------------------------------------- pelvis Jacobian
@pytest.mark.parametrize("side", [RIGHT, LEFT])
def test_pelvis_jacobian_keeps_the_foot_fixed(plant_and_driver, side):
    plant, drv = plant_and_driver
    plant.reset()
    m, d = plant.model, plant.data
    c = drv.coords
    foot = int(drv._feet[side][0])

    def foot_pose():
        mujoco.mj_kinematics(m, d)
        return np.array([d.xpos[foot][0], d.xpos[foot][2], np.arctan2(d.xmat[foot][2], d.xmat[foot][0])])

    q0, qd0 = d.qpos[c.qadr].copy(), d.qvel[c.dadr].copy()
    mujoco.mj_forward(m, d)
    jp = drv.pelvis_jacobian(m, d, side)
    p0 = foot_pose()
    legs = drv._legs[3 * side:3 * side + 3]
    for k in range(3):
        eps = 1e-4
        dq = np.zeros(3)
        dq[k] = eps
        q = q0.copy()
        q[legs] += dq
        q[drv._pel] += jp @ dq
        c.set_state(d, q, qd0)
        moved = np.abs(foot_pose() - p0).max()
        q = q0.copy()
        q[legs] += dq                                                    # the same joint move, pelvis held
        c.set_state(d, q, qd0)
        unheld = np.abs(foot_pose() - p0).max()
        assert moved < 0.02 * unheld, (k, moved, unheld)
    c.set_state(d, q0, qd0)


def test_driver_act_outputs_excitations_and_reports(plant_and_driver):
    plant, drv = plant_and_driver
    plant.reset()
    plant.step(40)
    u = drv.act(plant.model, plant.data, plant.time)
    assert u.shape == (18,) and np.all((u >= 0) & (u <= 1))
    assert drv.last_torque.shape == (6,) and np.isfinite(drv.last_torque).all()
    assert np.allclose(drv.last_residual, 0.0)                          # default: no pelvis support
    assert 0.0 <= drv.phase(plant.time) < 1.0


def test_invalid_actuation_is_rejected():
    probe = MujocoPlant(ModelVariant())
    with pytest.raises(ValueError, match="actuation"):
        BalanceDriver(probe.model, actuation="springs")


# ----------------------------------------------------------------------------- 30 s on the HIL plant
def _walk_30s_checks(plant: MujocoPlant, drv: BalanceDriver) -> None:
    """30 s on the plant: no NaN, no fall, no residual, no floor penetration, steps, progress, GRF peaks."""
    m, d = plant.model, plant.data
    spheres = plant._sphere_geoms
    radii = m.geom_size[spheres, 0]
    feet = ("calcn_r", "toes_r", "calcn_l", "toes_l", "talus_r", "talus_l", "orthosis_foot_plate")
    not_feet = [i for i in range(2, m.nbody) if m.body(i).name not in feet]
    x0 = float(d.qpos[drv.coords.qadr[drv._tx]])
    deepest = peak = 0.0
    lowest_body = np.inf
    for _ in range(int(round(30.0 / plant.dt / 20))):
        plant.step(20)
        assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
        assert not plant.fallen, f"fell at {plant.time:.2f} s"
        assert np.allclose(drv.last_residual, 0.0)
        deepest = max(deepest, float(np.max(radii - d.geom_xpos[spheres, 2])))
        lowest_body = min(lowest_body, float(d.xipos[not_feet, 2].min()))
        peak = max(peak, float(plant.grf()[:, 1].max()) / plant.body_weight)
    assert plant.time == pytest.approx(30.0)
    assert deepest < 0.04                      # m: compliant spheres only (the bound of test_physics_plant's 30 s test)
    assert lowest_body > 0.0                   # nothing but the (compliant) feet reaches the floor
    assert drv.phase_machine.strikes >= 40     # it steps (about 2 heel strikes a second)
    assert d.qpos[drv.coords.qadr[drv._tx]] - x0 > 10.0      # and walks forward (m)
    assert peak < 3.0                          # vertical GRF peak per foot, body weights


@pytest.mark.slow
def test_muscle_walker_30s_without_pelvis_support_or_reserves():
    """Driver (b) by its 18 muscles alone (default gains, reserves 0, residual 0) on the plant with the
    orthosis and kinematic moving path points: 30 s of walking, contact stable."""
    probe = MujocoPlant(ModelVariant(), path_points="kinematic")
    drv = BalanceDriver(probe.model)
    assert drv.gains.reserve_limit == 0.0 and drv.residual_scale == 0.0
    plant = MujocoPlant(ModelVariant(), driver=drv, path_points="kinematic")
    _walk_30s_checks(plant, drv)
    assert np.allclose(drv.last_reserve, 0.0)


@pytest.mark.slow
def test_torque_walker_30s_contact_stability_without_pelvis_support():
    """The balance controller with ideal joint torques (TORQUE_WALKER_GAINS) on the plant with the
    orthosis, no pelvis residual: 30 s, no NaN, no fall, no floor penetration, steps and progress.
    On the slide-joint path points, where TORQUE_WALKER_GAINS were tuned: on MujocoPlant's default
    kinematic path points these gains fall at 4.7 s (measured, bench.physics `torque_walker`)."""
    probe = MujocoPlant(ModelVariant(), path_points="joints")
    drv = BalanceDriver(probe.model, gains=TORQUE_WALKER_GAINS, actuation="torque")
    plant = MujocoPlant(ModelVariant(), driver=drv, path_points="joints")
    _walk_30s_checks(plant, drv)


@pytest.mark.parametrize("solver", ["exact", "fast", "speed_configuration"])
def test_compiled_muscle_walker_30s_contact_stability(solver):
    """Driver (b) with its whole control law in the C step loop (`compile_balance_driver`; "exact" is
    bitwise the Python driver, "fast" its faster static optimisation, "speed_configuration" the HIL's fast
    default `fast_balance_driver`: 5 ms control, the adaptive solver - bench.physics's headline): the same
    30 s checks as the Python driver's slow test, cheap enough for the fast suite (~1-2 CPU s of physics)."""
    from hil_sim.balance_driver import FAST_CONTROL_DT, fast_balance_driver
    from hil_sim.muscle_solver import compile_balance_driver

    probe = MujocoPlant(ModelVariant())
    if solver == "speed_configuration":
        drv = fast_balance_driver(probe.model)
        assert drv.step_loop_solver == "adaptive" and drv.control_dt == FAST_CONTROL_DT
    else:
        drv = compile_balance_driver(BalanceDriver(probe.model), probe.model, solver=solver)
    plant = MujocoPlant(ModelVariant(), driver=drv)
    assert plant._bind_step_loop() == 3                    # hil_sim.plant_kernel.DRIVER_BALANCE
    _walk_30s_checks(plant, drv)
    assert np.allclose(drv.last_reserve, 0.0)
    if solver == "speed_configuration":          # the stopping rule and the kept lambda_max do their work
        calls = plant.time / drv.control_dt
        assert drv.solver_stats["iterations_total"] < 0.5 * drv.gains.iterations * calls
        assert 0 < drv.solver_stats["exact_lambdas"] < 0.5 * calls
