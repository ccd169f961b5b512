"""training.trajopt: FD linearisation, box QP, box-constrained iLQR (known linear systems + the real plant)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from training.trajopt import (
    LinearDynamics,
    PlantDynamics,
    box_qp,
    fd_jacobian,
    ilqr,
    lqr_gains,
    rollout,
    trajectory_cost,
)


def _system(seed=0, nx=4, nu=2, ny_extra=1):
    rng = np.random.default_rng(seed)
    A = np.eye(nx) + 0.1 * rng.normal(size=(nx, nx))
    B = 0.1 * rng.normal(size=(nx, nu))
    C = rng.normal(size=(ny_extra, nx))
    D = rng.normal(size=(ny_extra, nu))
    return A, B, C, D


def test_fd_jacobian_recovers_a_linear_system():
    A, B, C, D = _system()

    def f(x, u):
        return np.concatenate([A @ x + B @ u, C @ x + D @ u])
    x, u = np.array([0.3, -1.0, 0.2, 0.5]), np.array([0.4, 0.9])
    for centred in (False, True):
        y, Fx, Fu = fd_jacobian(f, x, u, 1e-6, 1e-6, centred=centred, u_lo=0.0, u_hi=1.0)
        np.testing.assert_allclose(y, f(x, u))
        np.testing.assert_allclose(Fx, np.vstack([A, C]), atol=1e-7)
        np.testing.assert_allclose(Fu, np.vstack([B, D]), atol=1e-7)


def test_fd_jacobian_steps_away_from_the_bound_and_sees_curvature():
    calls = []

    def f(x, u):
        calls.append(u.copy())
        return np.array([u[0] ** 2 + x[0] ** 3])
    _y, Fx, Fu = fd_jacobian(f, np.array([1.0]), np.array([1.0]), 1e-6, 1e-6, u_lo=0.0, u_hi=1.0)
    assert all(c[0] <= 1.0 for c in calls)               # never past the upper bound
    assert Fu[0, 0] == pytest.approx(2.0, abs=1e-5)
    assert Fx[0, 0] == pytest.approx(3.0, abs=1e-5)
    with pytest.raises(ValueError):
        fd_jacobian(f, np.array([1.0]), np.array([0.5]), 0.0, 1e-6)


def test_box_qp_matches_kkt_and_unconstrained_solution():
    rng = np.random.default_rng(1)
    M = rng.normal(size=(6, 6))
    H = M @ M.T + 0.5 * np.eye(6)
    g = rng.normal(size=6) * 3
    x, free, _L = box_qp(H, g, -np.inf * np.ones(6), np.inf * np.ones(6))
    np.testing.assert_allclose(x, -np.linalg.solve(H, g), atol=1e-8)
    assert free.all()
    lo, hi = -0.2 * np.ones(6), 0.3 * np.ones(6)
    x, free, _L = box_qp(H, g, lo, hi)
    assert np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12)
    grad = H @ x + g
    # KKT: zero gradient on free components, pushing outward on clamped ones
    np.testing.assert_allclose(grad[free], 0.0, atol=1e-7)
    assert np.all(grad[(x <= lo + 1e-12)] >= -1e-9) and np.all(grad[(x >= hi - 1e-12)] <= 1e-9)
    assert (~free).any()                                 # this instance has active bounds
    # no feasible point of a random sample is better
    val = 0.5 * x @ H @ x + g @ x
    for _ in range(2000):
        z = rng.uniform(lo, hi)
        assert 0.5 * z @ H @ z + g @ z >= val - 1e-9


def _condensed(A, B, x0, H, wx, wu):
    """Stacked least squares of the stage structure: X = S x0 + T U; cost 0.5|X|^2_wx + 0.5|U|^2_wu."""
    nx, nu = B.shape
    S = np.zeros((H * nx, nx))
    T = np.zeros((H * nx, H * nu))
    P = np.eye(nx)
    for k in range(H):
        P = A @ P
        S[k * nx:(k + 1) * nx] = P
        for j in range(k + 1):
            T[k * nx:(k + 1) * nx, j * nu:(j + 1) * nu] = np.linalg.matrix_power(A, k - j) @ B
    Wx = np.diag(np.tile(wx, H))
    Wu = np.diag(np.tile(wu, H))
    G = T.T @ Wx @ T + Wu
    g = T.T @ Wx @ S @ x0
    return G, g


def test_ilqr_on_a_linear_system_reaches_the_lqr_solution_in_one_iteration():
    A, B, _C, _D = _system(2)
    nx, nu = B.shape
    H = 25
    x0 = np.array([1.0, -0.5, 0.3, 0.8])
    wx = np.array([1.0, 2.0, 0.5, 1.0])
    wu = np.array([0.1, 0.2])
    dyn = LinearDynamics(A, B)
    Yref = np.zeros((H, nx))
    Uref = np.zeros((H, nu))
    res = ilqr(dyn, x0, np.zeros((H, nu)), Yref, Uref, wx, wu, lo=-np.inf, hi=np.inf, iterations=1, mu0=0.0,
               mu_min=0.0)
    G, g = _condensed(A, B, x0, H, wx, wu)
    U_opt = -np.linalg.solve(G, g).reshape(H, nu)
    np.testing.assert_allclose(res.U, U_opt, atol=1e-8)
    # the feedback gains are the Riccati gains of the same problem
    Ks = lqr_gains(A, B, np.diag(wx), np.diag(wu), H)
    for k in range(H):
        np.testing.assert_allclose(res.K[k], -Ks[k], atol=1e-8)
    more = ilqr(dyn, x0, res.U, Yref, Uref, wx, wu, lo=-np.inf, hi=np.inf, iterations=3)
    assert more.cost >= res.cost * (1 - 1e-12)          # nothing left to improve after the first step
    # FD-linearised dynamics give the same answer
    res_fd = ilqr(LinearDynamics(A, B, fd=True), x0, np.zeros((H, nu)), Yref, Uref, wx, wu, lo=-np.inf, hi=np.inf,
                  iterations=3, mu0=0.0, mu_min=0.0)
    np.testing.assert_allclose(res_fd.U, U_opt, atol=1e-5)


def test_ilqr_respects_the_box_and_reaches_the_constrained_optimum():
    A, B, _C, _D = _system(3)
    nx, nu = B.shape
    H = 20
    x0 = np.array([2.0, -1.5, 1.0, 1.2])
    wx = np.ones(nx)
    wu = np.full(nu, 0.01)
    lo, hi = -0.5, 0.5
    res = ilqr(LinearDynamics(A, B), x0, np.zeros((H, nu)), np.zeros((H, nx)), np.zeros((H, nu)), wx, wu,
               lo=lo, hi=hi, iterations=40, tol=1e-14)
    assert np.all(res.U >= lo) and np.all(res.U <= hi)
    assert np.any(np.isclose(np.abs(res.U), 0.5))        # the bound is active
    G, g = _condensed(A, B, x0, H, wx, wu)
    u_qp, _free, _L = box_qp(G, g, np.full(H * nu, lo), np.full(H * nu, hi), iterations=500, tol=1e-15)
    best = 0.5 * u_qp @ G @ u_qp + g @ u_qp
    got = 0.5 * res.U.reshape(-1) @ G @ res.U.reshape(-1) + g @ res.U.reshape(-1)
    assert got <= best + 1e-6 * abs(best)
    np.testing.assert_allclose(res.U.reshape(-1), u_qp, atol=1e-3)
    # cost never rises over the iterations
    assert all(b <= a + 1e-12 for a, b in zip(res.costs, res.costs[1:]))


def test_ilqr_tracks_outputs():
    """An output row (y = C x + D u) with a reference is driven towards it."""
    A, B, C, D = _system(4)
    nx, nu = B.shape
    H = 30
    dyn = LinearDynamics(A, B, C, D)
    wy = np.concatenate([np.zeros(nx), [100.0]])
    Yref = np.zeros((H, nx + 1))
    Yref[:, -1] = 0.7
    U0 = np.zeros((H, nu))
    res = ilqr(dyn, np.zeros(nx), U0, Yref, np.zeros((H, nu)), wy, np.full(nu, 1e-3), lo=-5, hi=5, iterations=5)
    _U, _X, Y0, _h = rollout(dyn, np.zeros(nx), U0, lo=-5, hi=5)
    assert np.mean(np.abs(res.Y[:, -1] - 0.7)) < 0.05 * np.mean(np.abs(Y0[:, -1] - 0.7))
    assert trajectory_cost(res.Y, res.U, Yref, np.zeros((H, nu)), wy, np.full(nu, 1e-3)) == pytest.approx(res.cost)


@pytest.fixture(scope="module")
def plant_env():
    from training.config import load_config
    from training.envs_plant import PlantStage1Env

    cfg = dataclasses.replace(load_config("training/configs/stage1_bc_balance_fitted.yaml").env,
                              random_init_phase=False)
    env = PlantStage1Env(cfg)
    env.reset(seed=0)
    return env


def test_plant_dynamics_restore_is_exact_and_fd_matches_the_one_step_response(plant_env):
    env = plant_env
    dyn = PlantDynamics(env)
    h0 = dyn.save()
    u = env.ref.excitations(env.t)
    _h1, y1 = dyn.step(h0, u)
    _h2, y2 = dyn.step(h0, u)                  # restored, same step: bitwise the same
    np.testing.assert_array_equal(y1, y2)
    assert y1.size == dyn.nx + 2 and dyn.nx == env.model.nq + env.model.nv + 18
    y, Fx, Fu = dyn.linearise(h0, u)
    np.testing.assert_array_equal(y, y1)
    # the linear model predicts the plant's own response to a small change of state and controls. The
    # controls are raised (the FD's side): at reset act == u, where MuJoCo's activation time constant
    # switches (activation vs deactivation), a kink the forward difference sees from one side only
    rng = np.random.default_rng(0)
    dx = np.concatenate([rng.normal(0, 2e-5, env.model.nq), rng.normal(0, 2e-4, env.model.nv), np.zeros(18)])
    du = np.clip(u + rng.uniform(0.0, 0.002, 18), 0, 1) - u
    x0 = dyn.state(h0)
    y_true = dyn._f(h0)(x0 + dx, u + du)
    pred = y + Fx @ dx + Fu @ du
    change = np.abs(y_true - y)
    err = np.abs(y_true - pred)
    big = change > 1e-9
    assert big.sum() > 30
    assert np.median(err[big] / change[big]) < 0.01      # the linear prediction explains the change
    assert np.max(err[:dyn.nq + dyn.nv]) < 0.05 * np.max(change[:dyn.nq + dyn.nv])
    # a smaller eps gives the same Jacobian (the FD is converged, not noise)
    dyn_small = PlantDynamics(env, eps_q=2e-6, eps_v=2e-5, eps_a=2e-5, eps_u=2e-5)
    _y, Fx2, Fu2 = dyn_small.linearise(h0, u)
    q = slice(0, env.model.nq + env.model.nv)
    assert np.linalg.norm(Fx2[q] - Fx[q]) < 0.05 * np.linalg.norm(Fx[q])
    assert np.linalg.norm(Fu2[q] - Fu[q]) < 0.05 * np.linalg.norm(Fu[q])
