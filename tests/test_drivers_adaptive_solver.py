"""The "adaptive" static optimisation of the compiled BalanceDriver (`bls_fista_adaptive`,
`BoundedLeastSquares.solve_adaptive`): it converges to the bounded least-squares solution, its step never
exceeds 1 / lambda_max (kept lambda_max + Weyl bound), the stopping rule stops early, bad options are refused."""

from __future__ import annotations

import numpy as np
import pytest

from hil_sim import muscle_solver as ms

pytestmark = pytest.mark.skipif(not ms.available(), reason="no C compiler: the numpy solver is used")


def _driver_shaped(rng, nm=18, nj=6, ew=0.1):
    """A problem shaped like BalanceDriver's stacked one: [tpa | I; ew I | 0; 0 | I] (30 x 24)."""
    tpa = rng.normal(size=(nj, nm)) * rng.uniform(5.0, 80.0, nm) * (rng.uniform(size=(nj, nm)) < 0.5)
    tpa[0, np.flatnonzero(~tpa.any(axis=0))] = 10.0               # every muscle acts on some joint
    a = np.zeros((2 * nj + nm, nm + nj))
    a[:nj, :nm], a[:nj, nm:] = tpa, np.eye(nj)
    a[nj + np.arange(nm), np.arange(nm)] = ew
    a[nj + nm + np.arange(nj), nm + np.arange(nj)] = 1.0
    b = np.zeros(2 * nj + nm)
    b[:nj] = rng.normal(size=nj) * 60.0
    lo = np.concatenate([rng.uniform(0.0, 0.1, nm), np.zeros(nj)])
    hi = np.concatenate([lo[:nm] + rng.uniform(0.3, 0.9, nm), np.zeros(nj)])   # reserves fixed at 0
    return a, b, lo, hi


def _normalised_h(a):
    s = np.linalg.norm(a, axis=0)
    s[s == 0.0] = 1.0
    an = a / s
    return an.T @ an


def test_adaptive_converges_to_the_bounded_least_squares_solution():
    rng = np.random.default_rng(3)
    for _ in range(10):
        a, b, lo, hi = _driver_shaped(rng)
        sv = ms.BoundedLeastSquares(*a.shape)
        sv.a[:], sv.b[:], sv.lo[:], sv.hi[:] = a, b, lo, hi
        ref = ms.bounded_least_squares(a, b, lo, hi, iterations=20000)
        got = sv.solve_adaptive(iterations=20000, tol=1e-12)
        np.testing.assert_allclose(got, ref, atol=1e-7)
        assert np.all(got >= lo - 1e-12) and np.all(got <= hi + 1e-12)
        assert sv.last_iterations < 20000                     # stopped by its rule, not the cap


def test_adaptive_step_never_exceeds_one_over_lambda_max():
    """A drifting sequence of problems (the matrix changes a little per call, as between control periods):
    the kept lambda_max is recomputed only now and then, and the step's L = lambda_ref (1 + safety) +
    ||h - h_ref||_F is always >= lambda_max(h)."""
    rng = np.random.default_rng(11)
    a, b, lo, hi = _driver_shaped(rng)
    sv = ms.BoundedLeastSquares(*a.shape)
    n = a.shape[1]
    st = sv.adaptive_state
    exact_before = 0
    x = None
    for _ in range(300):
        a[:6, :18] *= 1.0 + 0.01 * rng.normal(size=(6, 18))   # ~1 % per call
        sv.a[:], sv.b[:], sv.lo[:], sv.hi[:] = a, b, lo, hi
        if x is not None:
            sv.x0[:] = np.clip(x, lo, hi)
        h = _normalised_h(a)
        lam_true = np.linalg.eigvalsh(h).max()
        x = sv.solve_adaptive(x0=x is not None, tol=1e-4, lambda_every=50, lambda_bound=0.15, lambda_safety=1e-3)
        lam_ref, h_ref = st[n + 1], st[n + 6:].reshape(n, n)
        assert lam_ref >= np.linalg.eigvalsh(h_ref).max() * (1.0 - 1e-9)      # Lanczos on h_ref
        bound = lam_ref * (1.0 + 1e-3) + np.linalg.norm(h - h_ref)
        assert bound >= lam_true                                               # so the step is <= 1 / lambda_max
        exact_before = int(st[n + 4])
    assert 300 / 50 <= exact_before < 150                    # kept between calls, recomputed now and then


def test_adaptive_warm_start_stops_early_and_matches_a_long_solve():
    rng = np.random.default_rng(5)
    a, b, lo, hi = _driver_shaped(rng)
    sv = ms.BoundedLeastSquares(*a.shape)
    sv.a[:], sv.b[:], sv.lo[:], sv.hi[:] = a, b, lo, hi
    ref = ms.bounded_least_squares(a, b, lo, hi, iterations=20000)
    sv.x0[:] = np.clip(ref + 0.01 * rng.normal(size=ref.shape), lo, hi)     # near the answer, as per period
    got = sv.solve_adaptive(iterations=60, x0=True, tol=1e-4)
    assert 1 <= sv.last_iterations < 60
    assert np.abs(got - ref).max() < 0.01


def test_compile_balance_driver_refuses_bad_adaptive_options():
    import mujoco  # noqa: F401 - the plant below needs it

    from hil_sim.balance_driver import BalanceDriver
    from hil_sim.physics_plant import MujocoPlant

    model = MujocoPlant().model
    with pytest.raises(ValueError, match="solver"):
        ms.compile_balance_driver(BalanceDriver(model), model, solver="quick")
    with pytest.raises(ValueError, match="adaptive"):
        ms.compile_balance_driver(BalanceDriver(model), model, solver="fast", tol=1e-3)
    with pytest.raises(ValueError, match="adaptive"):
        ms.compile_balance_driver(BalanceDriver(model), model, solver="adaptive", tolerance=1e-3)
    with pytest.raises(ValueError, match="lambda_every"):
        ms.compile_balance_driver(BalanceDriver(model), model, solver="adaptive", lambda_every=0)


def _structured(tpa, c, ew, rw, lo, hi, x0, iterations, tol, safety=1e-3, every=50, bound=0.15, st=None):
    """`bal_solve_structured` (the compiled driver's "adaptive" solve) called directly."""
    from hil_sim import plant_kernel

    lib = plant_kernel.library()
    m, nm = tpa.shape
    n = nm + m
    f = lambda a: np.ascontiguousarray(a, dtype=float)  # noqa: E731
    tpa, c, lo, hi = f(tpa), f(c), f(lo), f(hi)
    x0 = None if x0 is None else f(x0)
    x, work, scratch = np.zeros(n), np.zeros(2 * n * n + 10 * n), np.zeros(n * n)
    st = np.zeros(n + 6 + n * n) if st is None else st
    it = lib.bal_solve_structured(m, nm, tpa.ctypes.data, c.ctypes.data, ew, rw, lo.ctypes.data, hi.ctypes.data,
                                  None if x0 is None else x0.ctypes.data, iterations, tol, every, bound, safety,
                                  x.ctypes.data,
                                  work.ctypes.data, scratch.ctypes.data, st.ctypes.data)
    return x, it


@pytest.mark.parametrize("case", ["reserves_fixed", "reserves_free", "muscles_pinned"])
def test_structured_solve_equals_the_stacked_bounded_least_squares(case):
    """The loop's structured solve minimises the same stacked problem torques_to_activations builds."""
    rng = np.random.default_rng({"reserves_fixed": 1, "reserves_free": 2, "muscles_pinned": 3}[case])
    ew, rw = 0.1, 1.0
    for _ in range(5):
        a, b, lo, hi = _driver_shaped(rng, ew=ew)
        a[6 + 18 + np.arange(6), 18 + np.arange(6)] = rw
        if case == "reserves_free":
            lo[18:], hi[18:] = -5.0, 5.0
        if case == "muscles_pinned":
            hi[:3] = lo[:3] = 0.2                     # three muscles fixed at a nonzero activation
        tpa, c = a[:6, :18], b[:6]
        ref = ms.bounded_least_squares(a, b, lo, hi, iterations=40000)
        got, it = _structured(tpa, c, ew, rw, lo, hi, None, 40000, 1e-13)
        assert 0 < it < 40000
        f_got, f_ref = float(np.sum((a @ got - b) ** 2)), float(np.sum((a @ ref - b) ** 2))
        # the same minimum (some of these problems are nearly flat along a direction: the minimiser is
        # known only to ~1e-5 there, the reference itself moves that much between 4e4 and 4e5 iterations)
        assert f_got <= f_ref * (1.0 + 1e-12) + 1e-12
        np.testing.assert_allclose(got, ref, atol=1e-4)
        assert np.all(got >= lo - 1e-12) and np.all(got <= hi + 1e-12)
        start = np.clip(ref + 0.01, lo, hi)           # near the answer, as from the previous period
        warm, it_warm = _structured(tpa, c, ew, rw, lo, hi, start, 60, 1e-4)
        f_warm, f_start = float(np.sum((a @ warm - b) ** 2)), float(np.sum((a @ start - b) ** 2))
        assert it_warm < 60                           # stopped by the rule
        assert f_warm - f_ref <= 0.01 * (f_start - f_ref) + 1e-9 * f_ref      # most of the way to the minimum


def test_structured_step_never_exceeds_one_over_lambda_max():
    """Drifting problems through one solver state: the kept lambda_max(G) plus the Weyl term and the largest
    diagonal entry bound lambda_max of the free variables' normalised Hessian on every call."""
    rng = np.random.default_rng(21)
    ew, rw = 0.1, 1.0
    a, b, lo, hi = _driver_shaped(rng, ew=ew)
    n = a.shape[1]
    st = np.zeros(n + 6 + n * n)
    x = None
    for _ in range(200):
        a[:6, :18] *= 1.0 + 0.01 * rng.normal(size=(6, 18))
        tpa, c = a[:6, :18], b[:6]
        x, _it = _structured(tpa, c, ew, rw, lo, hi, None if x is None else np.clip(x, lo, hi), 60, 1e-4, st=st)
        s = 1.0 / np.linalg.norm(a, axis=0)
        free = lo < hi
        h = (a * s).T @ (a * s)
        lam_true = np.linalg.eigvalsh(h[np.ix_(free, free)]).max()
        t_f = (a[:6] * s)[:, free]
        g = t_f @ t_f.T
        dmax = float(np.max(np.where(np.arange(n) < 18, ew * ew, rw * rw)[free] * s[free] ** 2))
        g_ref = st[n + 6:n + 6 + 36].reshape(6, 6)
        bound = st[n + 1] * (1.0 + 1e-3) + np.linalg.norm(g - g_ref) + dmax
        assert bound >= lam_true * (1.0 - 1e-12)
    assert 200 / 50 <= st[n + 4] < 100                    # kept between calls, recomputed now and then
