"""Muscle static optimisation in C: the drivers' bounded least squares without numpy's per-iteration cost.

The drivers (b) map joint torques / accelerations to 18 muscle activations by a bounded least squares
solved with accelerated projected gradient (FISTA, `hil_sim.drivers.bounded_least_squares`): 60-80
iterations of small numpy operations, ~70 % of `BalanceDriver.act` and most of `TrackingDriver.act`.
This module runs the same iteration in C (`bls_fista` in `hil_sim.plant_kernel`'s library, compiled
with the plant kernel): the same column normalisation, the same step size 1 / lambda_max(h) (lambda_max
by Householder tridiagonalisation and Sturm bisection to 2e-16 relative instead of LAPACK's eigvalsh),
the same clipping and momentum sequence. Only the floating-point summation order differs, so the results equal the numpy version's to
round-off (~1e-12 on activations; `tests/test_drivers_muscle_solver.py` asserts <= 1e-9 on random and on
real driver problems).

* `bounded_least_squares(a, b, lower, upper, x0=None, iterations=60)`: drop-in for
  `hil_sim.drivers.bounded_least_squares` (pure function; the numpy version where no C compiler exists).
* `torques_to_activations(...)`: drop-in for `hil_sim.balance_driver.torques_to_activations` (same
  arguments, same (activations, reserves) result), the stacked matrix built in preallocated buffers.
* `BoundedLeastSquares(m, n)`: the solver object behind both (buffers for one problem shape).
* `available()`: whether the C path is in use (`AFO_MUSCLE_SOLVER=python` at first use forces numpy;
  it also turns off the compiled muscle laws of `hil_sim.cmc_driver`).

Units: whatever the caller's rows carry (N*m, activations); pure functions, no MuJoCo.
"""

from __future__ import annotations

import os

import numpy as np

from hil_sim import plant_kernel

_LIB: list = []          # [library or None], resolved on first use


def _lib():
    if not _LIB:
        off = os.environ.get("AFO_MUSCLE_SOLVER", "c").lower() == "python"
        _LIB.append(None if off else plant_kernel.library())
    return _LIB[0]


def available() -> bool:
    """True when the compiled solver is used (else the numpy FISTA of `hil_sim.drivers`)."""
    return _lib() is not None


def _f64(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


class BoundedLeastSquares:
    """min ||a x - b||^2 subject to lower <= x <= upper for `a` of shape (m, n), in C.

    Buffers are allocated once; `solve` returns a new array and depends on its arguments only.
    `last_bisection_steps`: steps of the lambda_max bisection in the last solve."""

    def __init__(self, m: int, n: int):
        if m < 1 or n < 1:
            raise ValueError(f"BoundedLeastSquares needs m, n >= 1, got {m}, {n}")
        lib = _lib()
        if lib is None:
            raise RuntimeError(f"compiled solver unavailable ({plant_kernel.unavailable_reason() or 'AFO_MUSCLE_SOLVER=python'})")
        self.m, self.n = int(m), int(n)
        self._fn = lib.bls_fista
        self._work = np.zeros(m * n + n * n + 7 * n)
        self._scratch = np.zeros(n * n)
        self.last_bisection_steps = 0

    def solve(self, a: np.ndarray, b: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              x0: np.ndarray | None = None, iterations: int = 60) -> np.ndarray:
        m, n = self.m, self.n
        a, b, lo, hi = _f64(a), _f64(b), _f64(lower), _f64(upper)
        if a.shape != (m, n) or b.shape != (m,) or lo.shape != (n,) or hi.shape != (n,):
            raise ValueError(f"shapes a {a.shape}, b {b.shape}, lower {lo.shape}, upper {hi.shape} do not fit "
                             f"this solver's ({m}, {n})")
        x = np.empty(n)
        x0p = None
        if x0 is not None:
            x0c = _f64(x0)
            if x0c.shape != (n,):
                raise ValueError(f"x0 has shape {x0c.shape}, expected ({n},)")
            x0p = x0c.ctypes.data
        self.last_bisection_steps = self._fn(m, n, a.ctypes.data, b.ctypes.data, lo.ctypes.data, hi.ctypes.data,
                                             x0p, int(iterations), 0, x.ctypes.data, self._work.ctypes.data,
                                             self._scratch.ctypes.data)
        return x


_SOLVERS: dict[tuple[int, int], BoundedLeastSquares] = {}


def _solver(m: int, n: int) -> BoundedLeastSquares:
    s = _SOLVERS.get((m, n))
    if s is None:
        s = _SOLVERS[(m, n)] = BoundedLeastSquares(m, n)
    return s


def bounded_least_squares(a: np.ndarray, b: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                          x0: np.ndarray | None = None, iterations: int = 60) -> np.ndarray:
    """Drop-in for `hil_sim.drivers.bounded_least_squares` (same arguments and result to round-off),
    in C where available. Pure function (fixed power-iteration start)."""
    if not available():
        from hil_sim.drivers import bounded_least_squares as numpy_bls

        return numpy_bls(a, b, lower, upper, x0=x0, iterations=iterations)
    a = np.asarray(a, dtype=float)
    if a.ndim != 2:
        raise ValueError(f"a must be a 2-D matrix, got shape {a.shape}")
    return _solver(*a.shape).solve(a, b, lower, upper, x0=x0, iterations=iterations)


_STACKS: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}


def torques_to_activations(tau: np.ndarray, torque_per_act: np.ndarray, passive: np.ndarray,
                           lower: np.ndarray, upper: np.ndarray, effort_weight: float = 1e-2,
                           reserve_limit: float = 0.0, reserve_weight: float = 1.0,
                           x0: np.ndarray | None = None, iterations: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Drop-in for `hil_sim.balance_driver.torques_to_activations` (static optimisation)

        min || A a + passive + r - tau ||^2 + effort_weight ||a||^2 + reserve_weight ||r||^2,
        lower <= a <= upper, |r| <= reserve_limit,

    A = `torque_per_act` (m joints, n muscles, N*m per unit activation); returns (a (n,), r (m,)).
    The same stacked problem the numpy version solves, assembled in preallocated buffers."""
    tpa = np.asarray(torque_per_act, dtype=float)
    if tpa.ndim != 2:
        raise ValueError(f"torque_per_act must be (joints, muscles), got shape {tpa.shape}")
    m, n = tpa.shape
    st = _STACKS.get((m, n))
    if st is None:
        a_rows = np.zeros((2 * m + n, n + m))
        a_rows[:m, n:] = np.eye(m)
        st = _STACKS[(m, n)] = (a_rows, np.zeros(2 * m + n), np.empty(n + m), np.empty(n + m))
    a_rows, b, lo, hi = st
    a_rows[:m, :n] = tpa
    ew, rw = np.sqrt(effort_weight), np.sqrt(reserve_weight)
    idx_n, idx_m = np.arange(n), np.arange(m)
    a_rows[m + idx_n, idx_n] = ew
    a_rows[m + n + idx_m, n + idx_m] = rw
    np.subtract(tau, passive, out=b[:m])
    rl = float(reserve_limit)
    lo[:n] = lower
    lo[n:] = -rl
    hi[:n] = upper
    hi[n:] = rl
    if available():
        sol = _solver(2 * m + n, n + m).solve(a_rows, b, lo, hi, x0=x0, iterations=iterations)
    else:                                    # no C compiler: the numpy FISTA on the same stacked problem
        from hil_sim.drivers import bounded_least_squares as numpy_bls

        sol = numpy_bls(a_rows, b, lo, hi, x0=x0, iterations=iterations)
    return sol[:n], sol[n:]
