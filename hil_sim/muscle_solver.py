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
* `BalanceMuscleMap(driver)` / `accelerate_balance_driver(driver)`: `BalanceDriver`'s muscle matrix
  (moment arms on the leg coordinates x healthy force-length-velocity gains, passive torques) and its
  reachable-activation bounds in C, and its static optimisation through `torques_to_activations`:
  the driver's own methods replaced on that instance (bounds bitwise, the rest to round-off).
* `available()`: whether the C path is in use (`AFO_MUSCLE_SOLVER=python` at first use forces numpy;
  it also turns off the compiled muscle laws of `hil_sim.cmc_driver`).

Units: whatever the caller's rows carry (N*m, activations); pure functions, no MuJoCo.
"""

from __future__ import annotations

import ctypes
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
        # input / output buffers with their addresses taken once (`arr.ctypes` costs microseconds a call)
        self.a, self.b = np.zeros((m, n)), np.zeros(m)
        self.lo, self.hi, self.x0, self.x = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
        addr = {k: ctypes.c_void_p(getattr(self, k).ctypes.data) for k in ("a", "b", "lo", "hi", "x0", "x")}
        self._p = addr
        self._pw, self._ps = ctypes.c_void_p(self._work.ctypes.data), ctypes.c_void_p(self._scratch.ctypes.data)
        self.last_bisection_steps = 0
        self._fast = lib.bls_fista_fast
        self.power_state = np.zeros(n + 1)  # solve_fast's warm start: Ritz vector + lambda (zero: none)
        self._pv = ctypes.c_void_p(self.power_state.ctypes.data)
        self.last_power_iterations = 0
        self._adaptive = lib.bls_fista_adaptive
        #: solve_adaptive's state (`bls_fista_adaptive`'s st: Ritz vector, lambda, kept lambda and matrix, counts)
        self.adaptive_state = np.zeros(n + 6 + n * n)
        self._pa = ctypes.c_void_p(self.adaptive_state.ctypes.data)

    def solve(self, a: np.ndarray, b: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              x0: np.ndarray | None = None, iterations: int = 60) -> np.ndarray:
        """The solution (a new array). Arguments that are this object's own buffers (`a`, `b`, `lo`,
        `hi`, `x0`) are used in place; others are copied in (shapes checked)."""
        m, n = self.m, self.n
        for name, val, shape in (("a", a, (m, n)), ("b", b, (m,)), ("lo", lower, (n,)), ("hi", upper, (n,))):
            buf = getattr(self, name)
            if val is not buf:
                val = np.asarray(val, dtype=np.float64)
                if val.shape != shape:
                    raise ValueError(f"shapes a {np.shape(a)}, b {np.shape(b)}, lower {np.shape(lower)}, upper "
                                     f"{np.shape(upper)} do not fit this solver's ({m}, {n})")
                buf[...] = val
        p = self._p
        x0p = None
        if x0 is not None:
            if x0 is not self.x0:
                x0c = np.asarray(x0, dtype=np.float64)
                if x0c.shape != (n,):
                    raise ValueError(f"x0 has shape {x0c.shape}, expected ({n},)")
                self.x0[:] = x0c
            x0p = p["x0"]
        self.last_bisection_steps = self._fn(m, n, p["a"], p["b"], p["lo"], p["hi"], x0p, int(iterations), 0,
                                             p["x"], self._pw, self._ps)
        return self.x.copy()


    def solve_fast(self, iterations: int = 60, x0: bool = False) -> np.ndarray:
        """`solve` on this object's own buffers (`a`, `b`, `lo`, `hi`, and `x0` if `x0`) with the "fast"
        solver (`bls_fista_fast` in C: lambda_max by power iteration warm-started from `power_state`
        instead of Householder + bisection, vectorised loops; the same FISTA). Equal to `solve` to ~1e-10
        relative; `last_power_iterations` (< 0: it fell back to the exact solve)."""
        p = self._p
        self.last_power_iterations = self._fast(self.m, self.n, p["a"], p["b"], p["lo"], p["hi"],
                                                p["x0"] if x0 else None, int(iterations), p["x"], self._pw,
                                                self._ps, self._pv)
        return self.x.copy()


    def solve_adaptive(self, iterations: int = 60, x0: bool = False, tol: float = 1e-4, lambda_every: int = 50,
                       lambda_bound: float = 0.15, lambda_safety: float = 1e-3) -> np.ndarray:
        """`solve` on this object's own buffers with the "adaptive" solver (`bls_fista_adaptive`: lambda_max
        kept in `adaptive_state` between calls under a Weyl bound, FISTA with restart stopped when its
        projected-gradient step is <= `tol`, at most `iterations`); `last_iterations`: this call's."""
        p = self._p
        self.last_iterations = self._adaptive(self.m, self.n, p["a"], p["b"], p["lo"], p["hi"],
                                              p["x0"] if x0 else None, int(iterations), float(tol),
                                              int(lambda_every), float(lambda_bound), float(lambda_safety), p["x"],
                                              self._pw, self._ps, self._pa)
        return self.x.copy()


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


_STACKS: dict[tuple[int, int], BoundedLeastSquares] = {}     # torques_to_activations' solvers
_ARANGE: dict[int, np.ndarray] = {}


def _arange(k: int) -> np.ndarray:
    r = _ARANGE.get(k)
    if r is None:
        r = _ARANGE[k] = np.arange(k)
    return r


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
    if available():
        sv = _STACKS.get((m, n))
        if sv is None:                  # a solver of its own per shape: the constant rows are set once
            sv = _STACKS[(m, n)] = BoundedLeastSquares(2 * m + n, n + m)
            sv.a[:m, n:] = np.eye(m)
        a_rows, b, lo, hi = sv.a, sv.b, sv.lo, sv.hi
    else:
        a_rows, b = np.zeros((2 * m + n, n + m)), np.zeros(2 * m + n)
        lo, hi = np.empty(n + m), np.empty(n + m)
        a_rows[:m, n:] = np.eye(m)
    a_rows[:m, :n] = tpa
    ew, rw = np.sqrt(effort_weight), np.sqrt(reserve_weight)
    idx_n, idx_m = _arange(n), _arange(m)
    a_rows[m + idx_n, idx_n] = ew
    a_rows[m + n + idx_m, n + idx_m] = rw
    np.subtract(tau, passive, out=b[:m])
    b[m:] = 0.0
    rl = float(reserve_limit)
    lo[:n] = lower
    lo[n:] = -rl
    hi[:n] = upper
    hi[n:] = rl
    if available():
        if x0 is not None:
            sv.x0[:] = x0
        sol = sv.solve(a_rows, b, lo, hi, x0=None if x0 is None else sv.x0, iterations=iterations)
    else:                                    # no C compiler: the numpy FISTA on the same stacked problem
        from hil_sim.drivers import bounded_least_squares as numpy_bls

        sol = numpy_bls(a_rows, b, lo, hi, x0=x0, iterations=iterations)
    return sol[:n], sol[n:]


class BalanceMuscleMap:
    """`hil_sim.balance_driver.BalanceDriver._muscle_matrix` and `._reachable` in C for one driver
    (reads the driver's muscle ids, coupling tables, healthy muscle parameters and activation dynamics).

    `muscle_matrix(model, data)` -> (tpa (6, 18) N*m per unit activation, passive (6,) N*m): the numpy
    version's arithmetic up to the summation order of its two small matrix products (~1e-13 relative);
    `reachable(act)` -> (lo, hi): bitwise the numpy version."""

    def __init__(self, driver, model) -> None:
        lib = _lib()
        if lib is None:
            raise RuntimeError("compiled muscle code unavailable (no C compiler or AFO_MUSCLE_SOLVER=python)")
        self._mm, self._reach = lib.balance_muscle_matrix, lib.reachable_c
        i32 = lambda x: np.ascontiguousarray(x, dtype=np.int32)  # noqa: E731
        c = driver.coords
        self.nm = len(driver.muscle_ids)
        self.nv = int(model.nv)
        self._mus = i32(driver.muscle_ids)
        self._dadr = i32(c.dadr)
        self._cda = i32(driver._cda)
        self._cqb = i32(driver._cqb)
        self._ccol = i32([int(np.flatnonzero(driver._scatter[:, k])[0]) for k in range(driver._scatter.shape[1])])
        self._cx0 = _f64(driver._cx0)
        self._coef = _f64(driver._cc.reshape(-1, 5))
        self._legs = i32(driver._legs)
        self._lr, self._acc0, self._prm = _f64(driver._lr), _f64(driver._acc0), _f64(driver._prm)
        self._dyn = _f64(driver._dyn)
        self._h = float(driver.control_dt)
        self._amin = float(driver.gains.min_activation)
        nl = len(self._legs)
        self._row = np.zeros(self.nv)
        self._gain, self._bias = np.zeros(self.nm), np.zeros(self.nm)
        self._d1 = np.zeros(max(1, len(self._cda)))
        self._nl = nl
        ptr = ctypes.c_void_p
        self._data = None
        self._ln, self._vel, self._act = np.zeros(self.nm), np.zeros(self.nm), np.zeros(self.nm)
        self._lo, self._hi = np.zeros(self.nm), np.zeros(self.nm)
        self._tpa, self._pas = np.zeros((nl, self.nm)), np.zeros(nl)
        for name in ("ln", "vel", "act", "lo", "hi", "tpa", "pas", "row", "gain", "bias", "d1", "mus", "legs", "dyn"):
            setattr(self, f"_p{name}", ptr(getattr(self, f"_{name}").ctypes.data))
        self._static = [ptr(x.ctypes.data) for x in (self._lr, self._acc0, self._prm)]
        self._tables = [ptr(x.ctypes.data) for x in (self._dadr,)], [ptr(x.ctypes.data) for x in (
            self._cda, self._ccol, self._cqb, self._cx0, self._coef)]

    def _bind(self, data) -> list:
        """Addresses of `data`'s arrays (taken once per MjData; `arr.ctypes` costs microseconds)."""
        if self._data is not data:
            v = ctypes.c_void_p
            self._data = data
            self._dptr = [v(data.actuator_moment.ctypes.data), v(data.moment_rowadr.ctypes.data),
                          v(data.moment_rownnz.ctypes.data), v(data.moment_colind.ctypes.data)]
            self._qptr = v(data.qpos.ctypes.data)
        return self._dptr

    def muscle_matrix(self, model, data) -> tuple[np.ndarray, np.ndarray]:
        if model.nv != self.nv:
            raise ValueError(f"model nv {model.nv} differs from the driver's ({self.nv})")
        dptr = self._bind(data)
        ids = self._mus
        np.take(data.actuator_length, ids, out=self._ln)
        np.take(data.actuator_velocity, ids, out=self._vel)
        self._mm(self.nm, self._pmus, *dptr, self.nv, self._qptr, self._pln, self._pvel, *self._static,
                 self._prm.shape[1], len(self._dadr), *self._tables[0], len(self._cda), *self._tables[1], self._nl,
                 self._plegs, self._ptpa, self._ppas, self._prow, self._pgain, self._pbias, self._pd1)
        return self._tpa.copy(), self._pas.copy()

    def reachable(self, act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = np.asarray(act, dtype=np.float64)
        if a.shape != (self.nm,):
            raise ValueError(f"act has shape {a.shape}, expected ({self.nm},)")
        self._act[:] = a
        self._reach(self.nm, self._pact, self._pdyn, self._h, self._amin, self._plo, self._phi)
        return self._lo.copy(), self._hi.copy()


def accelerate_balance_driver(driver, model):
    """Run a `BalanceDriver`'s muscle mapping in C: its `_muscle_matrix`, `_reachable` and static
    optimisation (`_tta`) replaced on this instance by `BalanceMuscleMap` and `torques_to_activations`
    (the excitations already come from the compiled `hil_sim.drivers.excitation_for_activation`).
    `model`: the plant model the driver was built on. Returns the driver (unchanged where no C compiler
    exists). Results equal the numpy methods to round-off (`tests/test_drivers_muscle_solver.py`)."""
    if not available():
        return driver
    mm = BalanceMuscleMap(driver, model)
    driver._muscle_matrix = mm.muscle_matrix
    driver._reachable = mm.reachable
    driver._tta = torques_to_activations
    driver._muscle_map = mm
    return driver


def loop_eligible(driver) -> str | None:
    """None when `driver` can run as the compiled BalanceDriver of the step loop (`BalanceLoop`), else why not."""
    from hil_sim.balance_driver import BalanceDriver

    if type(driver) is not BalanceDriver:
        return f"{type(driver).__name__} is not a BalanceDriver (subclasses keep their own act)"
    if driver.actuation != "muscle":
        return f"actuation {driver.actuation!r} (only 'muscle' is compiled)"
    if driver.gains.stance_mode != "joint":
        return f"stance_mode {driver.gains.stance_mode!r} (only 'joint' is compiled)"
    if driver.gains.torso_mode not in ("stance_hip", "additive"):
        return f"torso_mode {driver.gains.torso_mode!r}"
    if tuple(int(h) for h in driver._hip) != (0, 3) or len(driver._legs) != 6 or len(driver._pel) != 3:
        return "unexpected leg / pelvis coordinate layout"
    if not available():
        return f"compiled muscle code unavailable ({plant_kernel.unavailable_reason() or 'AFO_MUSCLE_SOLVER=python'})"
    return None


#: `compile_balance_driver` solvers -> the C loop's code
SOLVER_CODES = {"exact": 0, "fast": 1, "adaptive": 2}
#: the "adaptive" solver's options (`compile_balance_driver(..., solver="adaptive", **options)`):
#: tol - stop when the projected-gradient step max |x_new - y| is <= tol (activations); lambda_safety -
#: relative margin on the lambda_max bound of the step; lambda_every / lambda_bound - recompute lambda_max
#: at least every this many calls, and whenever its matrix (the loop's 6 x 6 G, or the generic
#: `bls_fista_adaptive`'s normalised h) moved by more than lambda_bound * lambda_max (Frobenius) since; in
#: between the step uses lambda_ref (1 + lambda_safety) + ||M - M_ref||_F, never above 1 / lambda_max (Weyl).
ADAPTIVE_DEFAULTS = {"tol": 1e-4, "lambda_every": 50, "lambda_bound": 0.15, "lambda_safety": 1e-3}


def compile_balance_driver(driver, model, solver: str = "exact", **options):
    """Opt-in: run a `BalanceDriver`'s whole control law in C inside `MujocoPlant`'s step loop (one C call
    per `plant.step(n)`, no Python per control period; `hil_sim.plant_kernel.StepLoop` driver 3). The
    driver is first accelerated (`accelerate_balance_driver`): where the step loop cannot run it (Python
    step loop, `AFO_PLANT_LOOP=python`) it keeps that accelerated Python path, and the compiled loop is
    bitwise that path (`tests/test_drivers_balance_compiled.py`). Sets `driver.step_loop = "c"`; the
    driver's diagnostics (`t_ref`, `stance`, `last_*`, the phase machine) are written back after every
    `plant.step`. Raises ValueError for a driver the C code does not cover (`loop_eligible`).

    `solver`: "exact" (default; `bls_fista`, bitwise the Python driver) or "fast" (`bls_fista_fast`:
    the same static optimisation with lambda_max by warm-started Lanczos, the solve ~3x faster; activations
    equal to the exact solve to ~1e-10 per call, so a walk follows the exact one for a while and then
    drifts apart like any round-off change of a chaotic gait; the Python fallback stays exact) or
    "adaptive" (in the step loop `bal_solve_structured`: the same stacked problem solved on its structure -
    the free variables' Hessian is rank 6 plus diagonal, so each FISTA iteration costs 2 x 6 x 18 and the
    step is 1 / L with L = lambda_max of a 6 x 6 matrix G (1 + lambda_safety) + the largest diagonal term,
    >= lambda_max by Weyl, lambda_max(G) kept between calls under a Weyl bound (`lambda_every`,
    `lambda_bound`) -, FISTA warm-started from the previous call with adaptive restart and a stopping
    rule on the projected-gradient step (`tol`, activations), at most `gains.iterations` iterations; where
    that cannot run, `bls_fista_adaptive` on the stacked rows, which keeps its lambda_max the same way;
    `options`: `ADAPTIVE_DEFAULTS`'s
    keys; a different, looser solve than "exact" - its walk is checked by its statistics, not to
    round-off; `driver.solver_stats` after each `plant.step`)."""
    if solver not in SOLVER_CODES:
        raise ValueError(f"compile_balance_driver: solver must be one of {tuple(SOLVER_CODES)}, got {solver!r}")
    unknown = set(options) - set(ADAPTIVE_DEFAULTS)
    if unknown or (options and solver != "adaptive"):
        raise ValueError(f"compile_balance_driver: options {sorted(options)} are for solver='adaptive' only, "
                         f"with keys {sorted(ADAPTIVE_DEFAULTS)}")
    opt = {**ADAPTIVE_DEFAULTS, **options}
    if not (opt["tol"] >= 0.0 and opt["lambda_every"] >= 1 and opt["lambda_bound"] >= 0.0
            and opt["lambda_safety"] >= 0.0):
        raise ValueError(f"compile_balance_driver: adaptive options must be tol >= 0, lambda_every >= 1, "
                         f"lambda_bound >= 0, lambda_safety >= 0; got {opt}")
    why = loop_eligible(driver)
    if why is not None:
        raise ValueError(f"compile_balance_driver: {why}")
    accelerate_balance_driver(driver, model)
    driver.step_loop = "c"
    driver.step_loop_solver = solver
    if solver == "adaptive":
        driver.step_loop_options = opt
    return driver


class BalanceLoop:
    """The C `balance_args` of one compiled `BalanceDriver` bound to a plant's (model, data): tables,
    gains, buffers (all kept alive here) and the driver state copied in (`load`) and out (`store`)
    around each run of the step loop. `act(t)`: one control call from Python (what the loop does)."""

    def __init__(self, driver, model, data, ctrl0: int = 0) -> None:
        why = loop_eligible(driver)
        if why is not None:
            raise ValueError(f"BalanceLoop: {why}")
        self.driver, self.model, self.data, self.ctrl0 = driver, model, data, int(ctrl0)
        self._build()

    def _build(self) -> None:

        drv, m, d = self.driver, self.model, self.data
        g = self._gains = drv.gains
        mm = getattr(drv, "_muscle_map", None) or BalanceMuscleMap(drv, m)
        c = drv.coords
        i32 = lambda x: np.ascontiguousarray(x, dtype=np.int32)  # noqa: E731
        nm, nv, n_ind = len(drv.muscle_ids), int(m.nv), len(c.names)
        rows, cols = 2 * 6 + nm, nm + 6
        k = self._keep = {
            "qadr": i32(c.qadr), "dadr": i32(c.dadr), "mus": i32(drv.muscle_ids), "legs": i32(drv._legs),
            "pel": i32(drv._pel), "leg_dofs": i32(drv._leg_dofs), "pel_dofs": i32(drv._pel_dofs),
            "foot_body": i32(np.concatenate(drv._feet)), "cda": mm._cda, "ccol": mm._ccol, "cqb": mm._cqb,
            "q_tab": _f64(drv._q_tab), "qd_tab": _f64(drv._qd_tab), "mom": _f64(drv._mom), "dref": _f64(drv._dref),
            "vref": _f64(drv._vref), "phase": _f64(list(drv.phase_machine.t_strike) + list(drv.phase_machine.step_s)),
            "kp": _f64([g.kp_hip, g.kp_knee, g.kp_ankle] * 2), "kd": _f64([g.kd_hip, g.kd_knee, g.kd_ankle] * 2),
            "kp_res": _f64(g.kp_residual), "kd_res": _f64(g.kd_residual), "lr": mm._lr, "acc0m": mm._acc0,
            "prm": mm._prm, "cx0": mm._cx0, "coef": mm._coef, "dyn": mm._dyn,
        }
        b = self._buf = {name: np.zeros(size) for name, size in (
            ("last_torque", 6), ("last_reserve", 6), ("last_residual", 3), ("last_activation", nm),
            ("last_unmet", 6), ("applied", nv), ("applied_new", nv), ("qref", n_ind), ("qdref", n_ind), ("tau", 6),
            ("ln", nm), ("vel", nm), ("actv", nm), ("lo", nm), ("hi", nm), ("tpa", 6 * nm), ("passive", 6),
            ("rowbuf", nv), ("gain", nm), ("bias", nm), ("d1", max(1, len(mm._cda))), ("a_rows", rows * cols),
            ("b_rows", rows), ("blo", cols), ("bhi", cols), ("x0", cols), ("x", cols),
            ("work", rows * cols + cols * cols + 7 * cols), ("scratch", cols * cols), ("u", nm), ("pstate", cols + 1),
            ("wstate", cols + 6 + cols * cols))}
        # the constant rows of muscle_solver.torques_to_activations' stacked problem, as it writes them
        a_rows = b["a_rows"].reshape(rows, cols)
        a_rows[:6, nm:] = np.eye(6)
        a_rows[6 + np.arange(nm), np.arange(nm)] = np.sqrt(g.effort_weight)
        a_rows[6 + nm + np.arange(6), nm + np.arange(6)] = np.sqrt(g.reserve_weight)
        data_arrays = {"qpos": d.qpos, "qvel": d.qvel, "xfrc": d.xfrc_applied, "subtree_com": d.subtree_com,
                       "xanchor": d.xanchor, "subtree_linvel": d.subtree_linvel, "act": d.act,
                       "act_len": d.actuator_length, "act_vel": d.actuator_velocity, "moment": d.actuator_moment,
                       "qfrc_applied": d.qfrc_applied, "ctrl": d.ctrl, "rowadr": d.moment_rowadr,
                       "rownnz": d.moment_rownnz, "colind": d.moment_colind}
        a = plant_kernel.BalArgs()
        for name, arr in {**data_arrays, **k, **b}.items():
            want = np.int32 if arr.dtype.kind == "i" else np.float64
            if not (arr.flags.c_contiguous and arr.dtype == want):
                raise RuntimeError(f"BalanceLoop: {name} is not a contiguous {want.__name__} array")
            setattr(a, name, arr.ctypes.data)
        a.subtree_vel = ctypes.cast(plant_kernel._mujoco_lib().mj_subtreeVel, ctypes.c_void_p).value
        a.m, a.d = m._address, d._address
        pm = drv.phase_machine
        a.n_ind, a.nv, a.nm, a.ctrl0 = n_ind, nv, nm, self.ctrl0
        a.tilt, a.tx, a.hip_r, a.hip_l = int(drv._tilt), int(drv._tx), int(drv._hip[0]), int(drv._hip[1])
        a.pelvis_body, a.ankle_r, a.ankle_l = int(drv._pelvis_body), int(drv._ankle_jnt[0]), int(drv._ankle_jnt[1])
        a.n_tab, a.stride, a.nc, a.iterations = int(drv._n), int(mm._prm.shape[1]), len(mm._cda), int(g.iterations)
        a.double_stance_share, a.torso_additive = int(bool(g.double_stance_share)), int(g.torso_mode != "stance_hip")
        a.swing_hip_world, a.knee_scaled = int(bool(g.swing_hip_world)), int(g.stance_knee_scale != 1.0)
        a.bw, a.period = float(drv._bw), float(drv._period)
        for name in ("kp_swing_hip", "kd_swing_hip", "kp_torso", "kd_torso", "c_d", "c_v", "feedforward",
                     "max_torque", "lead_s", "torso_lean", "stance_knee_scale"):
            setattr(a, name, float(getattr(g, name)))
        a.reserve_limit = float(g.reserve_limit)
        a.ground_speed = float(drv.ground_speed)
        a.touchdown_bw, a.liftoff_bw, a.min_step = pm.touchdown_bw, pm.liftoff_bw, pm.min_step
        a.max_stretch, a.strike_offset, a.sync = pm.max_stretch, pm.strike_offset, pm.sync
        a.control_dt, a.amin = float(drv.control_dt), float(g.min_activation)
        self.args = a
        self.ref = ctypes.byref(a)
        self.ref_address = ctypes.addressof(a)
        self._n_cols = cols
        self._resets = drv.resets
        self._solver_key = None
        self._act = plant_kernel.library().balance_act_ext

    def load(self) -> None:
        """Copy the driver's state (phase machine, warm start, applied forces, residual scale) in."""
        drv, a, b = self.driver, self.args, self._buf
        if drv.gains is not self._gains:
            self._build()
            a, b = self.args, self._buf
        if drv.resets != self._resets:                # the driver was reset: so is the fast solver's
            self._resets = drv.resets                   # warm start (a reset run repeats a fresh one)
            b["pstate"][:] = 0.0
            b["wstate"][:] = 0.0
        pm = drv.phase_machine
        a.stance, a.swing_lifted, a.strikes, a.t_enter = int(pm.stance), int(bool(pm.swing_lifted)), int(pm.strikes), \
            float(pm.t_enter)
        a.t_ref = float(drv.t_ref)
        a.residual_scale = float(drv.residual_scale)
        key = (getattr(drv, "step_loop_solver", "exact"), getattr(drv, "step_loop_options", None))
        if key != self._solver_key:                   # the solver settings, set when they change
            solver, opt = key
            a.fast = SOLVER_CODES[solver]
            if solver == "adaptive":
                opt = {**ADAPTIVE_DEFAULTS, **(opt or {})}
                a.tol, a.lam_every = float(opt["tol"]), int(opt["lambda_every"])
                a.lam_bound, a.lam_safety = float(opt["lambda_bound"]), float(opt["lambda_safety"])
            self._solver_key = key
        b["last_activation"][:] = drv.last_activation
        b["last_reserve"][:] = drv.last_reserve
        b["last_residual"][:] = drv.last_residual
        b["applied"][:] = drv._applied

    def store(self) -> None:
        """Copy the state and diagnostics of the last control call out to the driver."""
        drv, a, b = self.driver, self.args, self._buf
        pm = drv.phase_machine
        pm.stance, pm.swing_lifted, pm.strikes, pm.t_enter = a.stance, bool(a.swing_lifted), a.strikes, a.t_enter
        drv.stance = a.stance
        drv.t_ref = a.t_ref
        drv.last_balance = (a.bal_d, a.bal_v)
        drv.last_activation = b["last_activation"].copy()
        drv.last_reserve = b["last_reserve"].copy()
        drv.last_residual = b["last_residual"].copy()
        drv.last_torque = b["last_torque"].copy()
        drv.last_unmet = b["last_unmet"].copy()
        drv._applied = b["applied"].copy()
        if a.fast == 2:
            ws, n = b["wstate"], self._n_cols
            drv.solver_stats = {"iterations_last": int(ws[n + 3]), "iterations_total": int(ws[n + 5]),
                                "exact_lambdas": int(ws[n + 4])}

    def act(self, t: float) -> np.ndarray:
        """One control call at plant time t (after mj_step1 and the contact pass): writes the excitations
        into data.ctrl[ctrl0:ctrl0 + 18] and the reserves / residual into qfrc_applied; returns the
        excitations. State in and out of the driver around it."""
        self.load()
        self._act(self.ref, float(t))
        self.store()
        return self._buf["u"].copy()
