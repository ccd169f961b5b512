"""Driver (b) `BalanceDriver` compiled into the step loop (`hil_sim.muscle_solver.compile_balance_driver`,
`hil_sim.plant_kernel.StepLoop` driver 3) against the Python driver it reproduces.

Tolerance: **bitwise** (0 difference) against the accelerated Python driver
(`accelerate_balance_driver`, the same compiled muscle code called from Python): the C control law
evaluates every IEEE operation of `BalanceDriver.act` in the same order (no contraction, `-ffp-contract=off`)
and calls the same `bls_fista`, `balance_muscle_matrix`, `reachable_c`, `excitation_c` and MuJoCo's own
`mj_subtreeVel`, so any difference is a bug, not round-off. The accelerated driver in turn equals the numpy
driver to round-off (`tests/test_drivers_muscle_solver.py`, 1e-8 after a 1 s walk)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hil_sim import plant_kernel
from hil_sim.balance_driver import TORQUE_WALKER_GAINS, BalanceDriver, BalanceGains
from hil_sim.model import ModelVariant
from hil_sim.muscle_solver import (
    BalanceLoop,
    accelerate_balance_driver,
    compile_balance_driver,
    loop_eligible,
)
from hil_sim.physics_plant import MujocoPlant

pytestmark = pytest.mark.skipif(not plant_kernel.available(), reason="no C compiler: the compiled driver is absent")


def _plant(gains: BalanceGains | None = None, compiled: bool = False, variant: ModelVariant | None = None):
    variant = variant or ModelVariant()
    probe = MujocoPlant(variant)
    drv = BalanceDriver(probe.model, gains=gains or BalanceGains())
    accelerate_balance_driver(drv, probe.model)
    if compiled:
        compile_balance_driver(drv, probe.model)
    return MujocoPlant(variant, driver=drv)


def _state(p: MujocoPlant) -> dict:
    d, drv = p.data, p.driver
    return {"qpos": d.qpos.copy(), "qvel": d.qvel.copy(), "act": d.act.copy(), "ctrl": d.ctrl.copy(),
            "qfrc_applied": d.qfrc_applied.copy(), "t_ref": np.array([drv.t_ref]),
            "stance": np.array([drv.stance, drv.phase_machine.stance]), "strikes": np.array([drv.phase_machine.strikes]),
            "t_enter": np.array([drv.phase_machine.t_enter]), "a": drv.last_activation.copy(),
            "reserve": drv.last_reserve.copy(), "residual": drv.last_residual.copy(), "torque": drv.last_torque.copy(),
            "balance": np.array(drv.last_balance, dtype=float)}


def _assert_same_walk(ref: MujocoPlant, alt: MujocoPlant, seconds: float, chunk: int = 20) -> None:
    assert alt._bind_step_loop() == plant_kernel.DRIVER_BALANCE
    for k in range(int(round(seconds / (chunk * ref.dt)))):
        # the actuator pattern of bench.physics (the orthosis fires in 30-60 % of the cycle)
        for p in (ref, alt):
            p.set_actuator_command(1.0 if 0.3 < p.truth().gait_phase < 0.6 else 0.0)
            p.step(chunk)
        a, b = _state(ref), _state(alt)
        for key in a:
            assert np.array_equal(a[key], b[key]), f"{key} differs after {(k + 1) * chunk} steps"
    assert not ref.fallen


def test_compiled_walk_is_bitwise_the_python_driver():
    ref, alt = _plant(), _plant(compiled=True)
    _assert_same_walk(ref, alt, 1.5)
    assert alt.driver.phase_machine.strikes >= 2          # heel strikes (stance switches) were in the window


def test_compiled_branches_bitwise_residual_reserves_additive_torso_knee_scale_sync():
    """Every optional branch of the control law: pelvis residual, reserves, additive torso torque,
    stance-knee scaling, partial phase sync, double-stance share (stance_hip)."""
    g = dataclasses.replace(BalanceGains(), residual_scale=0.5, reserve_limit=30.0, stance_knee_scale=1.3,
                            phase_sync=0.5, torso_mode="additive", lead_s=0.02)
    _assert_same_walk(_plant(g), _plant(g, compiled=True), 1.0)
    g2 = dataclasses.replace(BalanceGains(), double_stance_share=True, swing_hip_world=True, torso_lean=0.02)
    _assert_same_walk(_plant(g2), _plant(g2, compiled=True), 1.0)


def test_compiled_weak_plant_and_reset_and_residual_scale_annealing():
    v = ModelVariant.soleus(87.5)
    ref, alt = _plant(variant=v), _plant(variant=v, compiled=True)
    _assert_same_walk(ref, alt, 0.5)
    for p in (ref, alt):
        p.reset()
        p.driver.residual_scale = 0.3                      # changed between runs: read at every run
    _assert_same_walk(ref, alt, 0.5)


def test_balance_loop_act_equals_one_python_control_call():
    p = _plant()
    p.step(100)
    drv, m, d = p.driver, p.model, p.data
    from hil_sim.plant_kernel import StepLoop

    loop = StepLoop(p, p._kernel)
    loop.half1()                                           # mj_step1 + contacts: the state act sees
    saved = {k: getattr(d, k).copy() for k in ("qfrc_applied", "ctrl")}
    pm = drv.phase_machine
    state = (pm.stance, pm.t_enter, pm.swing_lifted, pm.strikes, drv.t_ref, drv.last_activation.copy(),
             drv.last_reserve.copy(), drv._applied.copy())
    u_py = drv.act(m, d, p.time)
    after_py = d.qfrc_applied.copy()
    d.qfrc_applied[:] = saved["qfrc_applied"]
    pm.stance, pm.t_enter, pm.swing_lifted, pm.strikes, drv.t_ref = state[:5]
    drv.last_activation, drv.last_reserve, drv._applied = state[5], state[6], state[7]
    u_c = BalanceLoop(drv, m, d).act(p.time)
    assert np.array_equal(u_py, u_c)
    assert np.array_equal(d.ctrl[:len(u_c)], u_c)
    assert np.array_equal(after_py, d.qfrc_applied)
    assert u_c.min() >= 0.0 and u_c.max() <= 1.0


def test_python_step_loop_keeps_the_accelerated_driver():
    """Without the C step loop (AFO_PLANT_LOOP=python) a compiled driver runs its accelerated Python path:
    the same numbers."""
    ref, alt = _plant(compiled=True), _plant(compiled=True)
    alt._loop = None
    alt.step_backend = "python"
    for _ in range(10):
        ref.step(20)
        alt.step(20)
    assert np.array_equal(ref.data.qpos, alt.data.qpos)
    assert np.array_equal(ref.data.ctrl, alt.data.ctrl)


def test_ineligible_drivers_are_refused_with_the_reason():
    probe = MujocoPlant(ModelVariant())
    cases = [(BalanceDriver(probe.model, gains=TORQUE_WALKER_GAINS, actuation="torque"), "actuation"),
             (BalanceDriver(probe.model, gains=dataclasses.replace(BalanceGains(), stance_mode="vmc")), "stance_mode")]
    for drv, word in cases:
        assert word in loop_eligible(drv)
        with pytest.raises(ValueError, match=word):
            compile_balance_driver(drv, probe.model)

    class Sub(BalanceDriver):
        pass

    assert "not a BalanceDriver" in loop_eligible(Sub(probe.model))


def test_fast_solver_equals_the_exact_one_on_the_walks_problems():
    """`solver="fast"` (`bls_fista_fast`: lambda_max by warm-started Lanczos + bisection of the small
    tridiagonal, the iteration on the free variables, vectorised loops) against `bls_fista` on the static
    optimisations of a real walk: activations within 1e-9 (observed ~1e-13: lambda_max agrees to ~1e-15,
    the rest is summation order amplified by 60 FISTA iterations). A walk with the fast solver then
    follows the exact one closely (chaotic gait: round-off grows, so only 1e-4 rad is asserted at 1 s)."""
    from hil_sim.muscle_solver import BoundedLeastSquares

    ex = _plant(compiled=True)
    fa = _plant(compiled=True)
    fa.driver.step_loop_solver = "fast"
    bl = None
    worst = 0.0
    for _ in range(20):
        ex.step(20)
        fa.step(20)
        bl = ex._loop._balance
        b = bl._buf
        rows, cols = len(b["b_rows"]), len(b["x"])
        sv = BoundedLeastSquares(rows, cols)
        sv.a[:] = b["a_rows"].reshape(rows, cols)
        sv.b[:], sv.lo[:], sv.hi[:], sv.x0[:] = b["b_rows"], b["blo"], b["bhi"], b["x0"]
        x_exact = sv.solve(sv.a, sv.b, sv.lo, sv.hi, x0=sv.x0, iterations=ex.driver.gains.iterations)
        x_fast = sv.solve_fast(ex.driver.gains.iterations, x0=True)
        assert sv.last_power_iterations >= 0                      # no fallback to the exact solve
        assert np.array_equal(x_exact, b["x"])                    # the loop's own exact solve
        worst = max(worst, float(np.abs(x_fast - x_exact).max()))
    assert worst <= 1e-9
    assert fa._loop._balance.args.fast == 1 and ex._loop._balance.args.fast == 0
    assert float(np.abs(fa.data.qpos - ex.data.qpos).max()) <= 1e-4
    assert not fa.fallen


def test_compile_balance_driver_rejects_an_unknown_solver():
    probe = MujocoPlant(ModelVariant())
    with pytest.raises(ValueError, match="solver"):
        compile_balance_driver(BalanceDriver(probe.model), probe.model, solver="quick")


def test_fast_solver_random_problems_fixed_variables_and_small_m():
    """bls_fista_fast on random bounded least squares: variables with lo == hi != 0 (folded into the
    gradient), a cold and a warm start, and m < 7 (the exact solve is used) - equal to bls_fista to 1e-9."""
    from hil_sim.muscle_solver import BoundedLeastSquares

    rng = np.random.default_rng(7)
    for m, n in ((30, 24), (12, 9), (5, 4)):
        sv = BoundedLeastSquares(m, n)
        for trial in range(6):
            sv.a[:] = rng.normal(size=(m, n)) * rng.uniform(0.1, 50.0, size=n)
            sv.b[:] = rng.normal(size=m) * 20.0
            sv.lo[:] = rng.uniform(-1.0, 0.2, size=n)
            sv.hi[:] = sv.lo + rng.uniform(0.0, 1.5, size=n)
            fixed = rng.random(n) < 0.25
            sv.hi[fixed] = sv.lo[fixed]
            sv.x0[:] = rng.uniform(-1.0, 1.0, size=n)
            exact = sv.solve(sv.a, sv.b, sv.lo, sv.hi, x0=sv.x0, iterations=60)
            fast = sv.solve_fast(60, x0=True)
            assert np.abs(fast - exact).max() <= 1e-9 * max(1.0, np.abs(exact).max()), (m, n, trial)
            assert np.allclose(fast[fixed], sv.lo[fixed], rtol=1e-14, atol=1e-15)   # scaled and back
            if m < 7:
                assert sv.last_power_iterations < 0                # fell back to the exact solve


def test_fast_solver_run_after_reset_repeats_the_first_run():
    """Lockstep determinism with solver="fast": its warm start (Lanczos vector) is cleared on the driver's
    reset, so a run after `plant.reset()` is bitwise the first run; new gains rebuild the C arguments."""
    p = _plant(compiled=True)
    p.driver.step_loop_solver = "fast"
    p.step(200)
    first = p.data.qpos.copy()
    p.reset()
    p.step(200)
    assert np.array_equal(first, p.data.qpos)
    p.driver.gains = dataclasses.replace(p.driver.gains, kp_torso=p.driver.gains.kp_torso * 1.01)
    p.step(20)                                   # rebuilt from the new gains, bound again: still runs in C
    assert p._loop._balance.args.kp_torso == pytest.approx(p.driver.gains.kp_torso)
    assert np.isfinite(p.data.qpos).all()
