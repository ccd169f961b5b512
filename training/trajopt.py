"""Trajectory optimisation through the real Stage 1 plant (issue 6): finite-difference linearisation,
box-constrained iLQR (box-DDP) and the pieces of a receding-horizon MPC teacher (`training.stage1_mpc`).

Dynamics interface (`Dynamics`): a *handle* is one full plant state; `step(h, u) -> (h_next, y)` advances
one control period with controls `u` held, `y` = the output vector whose first `nx` entries are the next
state `state(h_next)` (further entries: outputs the cost tracks, e.g. vertical GRFs);
`linearise(h, u) -> (y, Fx, Fu)` gives y and its Jacobians. `LinearDynamics` is the numpy model of
x' = A x + B u (+ C x + D u outputs) the tests check the solver on; `PlantDynamics` steps
`training.envs_plant.PlantStage1Env`'s `MujocoPlant`:

* state x = (qpos, qvel, muscle act) (nq + nv + 18; the model has no free joint, so x - x_bar is a plain
  difference). What else carries state across a control period, and is saved / restored with it but not
  perturbed: the contact-point sites (`model.site_pos` of the six Hunt-Crossley spheres, moved every step),
  the damper slopes (`actuator_biasprm[:, 2]`, rewritten every step before use), MuJoCo's `qacc_warmstart`
  (the solver's warm start, 4 joint equalities), the plant's step counter and time. The pneumatic actuator
  (Stage 1: attached, never commanded) stays empty. The path points are a function of qpos.
* u = the 18 excitations in [0, 1], held for `env.substeps` physics steps (one 5 ms control period).
* y = (x', right vGRF, left vGRF) in body weights, the plant's Hunt-Crossley law at the last physics step
  (what `afo-train eval stage1` records).

The plant's contact forces are computed in C between mj_step1 and mj_step2, so MuJoCo's `mjd_transitionFD`
does not see them: the Jacobians here are finite differences of whole control periods (forward by default,
one rollout per state / control column; centred on request), each perturbed rollout restored from the
nominal snapshot with `mj_copyData`. Controls are perturbed away from the nearest bound.

Solver (`ilqr`): Gauss-Newton iLQR on the cost sum_k 0.5 |y_k - y_ref_k|^2_Wy + 0.5 |u_k - u_ref_k|^2_Wu
(diagonal weights; y_k includes x_{k+1}, so the last stage is the terminal cost), controls boxed in
[lo, hi] by the projected-Newton box QP of Tassa, Mansard & Todorov (2014, "Control-limited differential
dynamic programming"): the clamped controls get no feedback. Levenberg-Marquardt regularisation on Quu,
backtracking line search on the true rollout cost.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import mujoco
import numpy as np

# --------------------------------------------------------------------------------------------- box QP


def box_qp(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, x0: np.ndarray | None = None,
           iterations: int = 50, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """min 0.5 x'Hx + g'x s.t. lo <= x <= hi by projected Newton (Tassa et al. 2014, Alg. 3).

    H must be symmetric positive definite. Returns (x, free mask, Cholesky factor of H[free, free] or None
    when nothing is free)."""
    H = np.asarray(H, dtype=float)
    g = np.asarray(g, dtype=float)
    n = g.size
    lo = np.broadcast_to(np.asarray(lo, dtype=float), (n,))
    hi = np.broadcast_to(np.asarray(hi, dtype=float), (n,))
    if np.any(lo > hi):
        raise ValueError("box_qp: lo must be <= hi")
    x = np.clip(np.zeros(n) if x0 is None else np.asarray(x0, dtype=float), lo, hi)
    free = np.ones(n, dtype=bool)
    L = None
    val = 0.5 * x @ H @ x + g @ x
    for _ in range(iterations):
        grad = g + H @ x
        clamped = ((x <= lo) & (grad > 0)) | ((x >= hi) & (grad < 0))
        free = ~clamped
        if not free.any():
            L = None
            break
        Hf = H[np.ix_(free, free)]
        L = np.linalg.cholesky(Hf)
        # Newton step on the free part with the clamped ones held
        rhs = grad[free]
        step = np.zeros(n)
        step[free] = -np.linalg.solve(L.T, np.linalg.solve(L, rhs))
        if np.linalg.norm(step[free]) < tol:
            break
        # projected line search
        a = 1.0
        improved = False
        gdir = grad @ step
        while a > 1e-10:
            xn = np.clip(x + a * step, lo, hi)
            vn = 0.5 * xn @ H @ xn + g @ xn
            if vn - val <= 0.1 * a * gdir:
                improved = True
                break
            a *= 0.5
        if not improved:
            break
        dv = val - vn
        x, val = xn, vn
        if dv < tol * (1.0 + abs(val)):
            break
    # the final free set at the solution
    grad = g + H @ x
    clamped = ((x <= lo + 1e-12) & (grad > 0)) | ((x >= hi - 1e-12) & (grad < 0))
    free = ~clamped
    L = np.linalg.cholesky(H[np.ix_(free, free)]) if free.any() else None
    return x, free, L


# ------------------------------------------------------------------------------- finite differences


def fd_jacobian(f: Callable[[np.ndarray, np.ndarray], np.ndarray], x: np.ndarray, u: np.ndarray,
                eps_x: np.ndarray | float, eps_u: np.ndarray | float, centred: bool = False,
                u_lo: np.ndarray | float = -np.inf, u_hi: np.ndarray | float = np.inf
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(y0, dy/dx, dy/du) of y = f(x, u) by finite differences (forward, or centred with `centred`).

    `eps_x`, `eps_u`: step per component (scalar or array). A forward control step that would cross
    `u_hi` is taken backwards; centred steps are shrunk to stay inside [u_lo, u_hi]."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    ex = np.broadcast_to(np.asarray(eps_x, dtype=float), x.shape)
    eu = np.broadcast_to(np.asarray(eps_u, dtype=float), u.shape)
    if np.any(ex <= 0) or np.any(eu <= 0):
        raise ValueError("fd_jacobian: eps must be > 0")
    lo = np.broadcast_to(np.asarray(u_lo, dtype=float), u.shape)
    hi = np.broadcast_to(np.asarray(u_hi, dtype=float), u.shape)
    y0 = np.asarray(f(x, u), dtype=float).copy()
    Fx = np.empty((y0.size, x.size))
    Fu = np.empty((y0.size, u.size))
    for i in range(x.size):
        xp = x.copy()
        xp[i] += ex[i]
        if centred:
            xm = x.copy()
            xm[i] -= ex[i]
            Fx[:, i] = (np.asarray(f(xp, u)) - np.asarray(f(xm, u))) / (2 * ex[i])
        else:
            Fx[:, i] = (np.asarray(f(xp, u)) - y0) / ex[i]
    for j in range(u.size):
        if centred:
            h = min(eu[j], hi[j] - u[j], u[j] - lo[j])
            if h <= 0:                    # on a bound: one-sided inward
                h = eu[j]
                s = -1.0 if u[j] + h > hi[j] else 1.0
                up = u.copy()
                up[j] += s * h
                Fu[:, j] = (np.asarray(f(x, up)) - y0) / (s * h)
                continue
            up, um = u.copy(), u.copy()
            up[j] += h
            um[j] -= h
            Fu[:, j] = (np.asarray(f(x, up)) - np.asarray(f(x, um))) / (2 * h)
        else:
            s = -1.0 if u[j] + eu[j] > hi[j] else 1.0
            up = u.copy()
            up[j] += s * eu[j]
            Fu[:, j] = (np.asarray(f(x, up)) - y0) / (s * eu[j])
    return y0, Fx, Fu


# -------------------------------------------------------------------------------------- dynamics


class LinearDynamics:
    """x' = A x + B u; outputs y = (x', C x + D u) (C, D optional). Handles are state vectors; `linearise`
    is exact (or by `fd_jacobian` with `fd=True`, for tests)."""

    def __init__(self, A, B, C=None, D=None, fd: bool = False):
        self.A, self.B = np.asarray(A, float), np.asarray(B, float)
        self.nx, self.nu = self.B.shape
        if self.A.shape != (self.nx, self.nx):
            raise ValueError(f"A must be ({self.nx}, {self.nx}), got {self.A.shape}")
        self.C = np.zeros((0, self.nx)) if C is None else np.asarray(C, float)
        self.D = np.zeros((self.C.shape[0], self.nu)) if D is None else np.asarray(D, float)
        self.fd = fd

    def _y(self, x, u):
        return np.concatenate([self.A @ x + self.B @ u, self.C @ x + self.D @ u])

    def state(self, h):
        return np.asarray(h, float)

    def step(self, h, u):
        y = self._y(np.asarray(h, float), np.asarray(u, float))
        return y[:self.nx].copy(), y

    def linearise(self, h, u):
        x = np.asarray(h, float)
        if self.fd:
            return fd_jacobian(self._y, x, np.asarray(u, float), 1e-6, 1e-6)
        return self._y(x, u), np.vstack([self.A, self.C]), np.vstack([self.B, self.D])


def plant_state(data: mujoco.MjData, muscles: np.ndarray) -> np.ndarray:
    """x = (qpos, qvel, act of the muscle actuators `muscles`): the plant state of `PlantDynamics`."""
    return np.concatenate([data.qpos, data.qvel, data.act[muscles]])


def set_plant_state(data: mujoco.MjData, muscles: np.ndarray, x: np.ndarray) -> None:
    """Write x (`plant_state`'s layout) into `data` (no forward pass)."""
    nq, nv = data.qpos.size, data.qvel.size
    data.qpos[:] = x[:nq]
    data.qvel[:] = x[nq:nq + nv]
    data.act[muscles] = x[nq + nv:]


@dataclasses.dataclass
class PlantHandle:
    """One saved plant state (everything a control period reads, see the module doc)."""
    data: mujoco.MjData
    site_pos: np.ndarray
    bias: np.ndarray
    steps: int
    time: float


class PlantDynamics:
    """`MujocoPlant` of a `PlantStage1Env` as `Dynamics` (one control period per step, excitations held).

    `eps_q`, `eps_v`, `eps_a`, `eps_u`: finite-difference steps for qpos (rad / m), qvel, act and the
    excitations. `centred`: centred differences (twice the rollouts). Counters: `n_steps` (control periods
    simulated), `lin_s` (wall seconds in `linearise`)."""

    def __init__(self, env, eps_q: float = 1e-5, eps_v: float = 1e-4, eps_a: float = 1e-4, eps_u: float = 1e-4,
                 centred: bool = False):
        self.env = env
        self.plant = env.plant
        self.model, self.data = env.model, env.data
        m = self.model
        self.nq, self.nv = m.nq, m.nv
        self.mus = np.asarray(env.muscle_ids)
        self.na = self.mus.size
        self.nx = self.nq + self.nv + self.na
        self.nu = self.na
        self.ny = self.nx + 2
        self.sites = np.array(self.plant._contact_sites)
        self.dampers = np.array(self.plant._damper_act)
        self.bw = float(env.body_weight_n)
        self.substeps = int(env.substeps)
        self.eps_x = np.concatenate([np.full(self.nq, eps_q), np.full(self.nv, eps_v), np.full(self.na, eps_a)])
        self.eps_u = float(eps_u)
        self.centred = bool(centred)
        self._cur = None                   # the handle the live plant is in, when known
        self._pool: list[PlantHandle] = []  # released handles, reused by save (MjData allocation is ~0.5 ms)
        self.n_steps = 0
        self.lin_s = 0.0

    # --- state
    def save(self, into: PlantHandle | None = None) -> PlantHandle:
        """The live plant's state as a handle (into a given one to reuse its buffers)."""
        m, d, p = self.model, self.data, self.plant
        if into is None and self._pool:
            into = self._pool.pop()
        if into is None:
            into = PlantHandle(mujoco.MjData(m), np.empty((self.sites.size, 3)), np.empty(self.dampers.size), 0, 0.0)
        mujoco.mj_copyData(into.data, m, d)
        into.site_pos[:] = m.site_pos[self.sites]
        into.bias[:] = m.actuator_biasprm[self.dampers, 2]
        into.steps, into.time = p._steps, p.time
        self._cur = into
        return into

    def release(self, handles) -> None:
        """Give handles back for reuse (the caller holds no other reference to them)."""
        for h in handles:
            if h is self._cur:
                self._cur = None
            self._pool.append(h)

    def restore(self, h: PlantHandle) -> None:
        m, d, p = self.model, self.data, self.plant
        mujoco.mj_copyData(d, m, h.data)
        m.site_pos[self.sites] = h.site_pos
        m.actuator_biasprm[self.dampers, 2] = h.bias
        p._steps, p.time = h.steps, h.time
        self._cur = h

    def state(self, h: PlantHandle) -> np.ndarray:
        return plant_state(h.data, self.mus)

    def _set_x(self, x: np.ndarray) -> None:
        set_plant_state(self.data, self.mus, x)

    def _output(self) -> np.ndarray:
        d = self.data
        g = self.plant.foot_forces
        return np.concatenate([d.qpos, d.qvel, d.act[self.mus],
                               [g[:3, 2].sum() / self.bw, g[3:, 2].sum() / self.bw]])

    def _advance(self, u: np.ndarray) -> np.ndarray:
        self.env._held.action = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        self.env.data.qfrc_applied[:] = 0.0
        self.plant.step(self.substeps)
        self.n_steps += 1
        return self._output()

    def step(self, h: PlantHandle, u: np.ndarray, into: PlantHandle | None = None) -> tuple[PlantHandle, np.ndarray]:
        """Advance from `h` one control period with `u`; (handle of the result, y). Raises FloatingPointError
        when the state goes non-finite or the plant's physics refuses it."""
        if self._cur is not h:
            self.restore(h)
        try:
            y = self._advance(u)
        except ValueError as exc:              # the EFM / contact kernels reject non-finite inputs
            self._cur = None
            raise FloatingPointError(str(exc)) from exc
        if not np.all(np.isfinite(y)):
            self._cur = None
            raise FloatingPointError("plant state went non-finite")
        return self.save(into), y

    def _f(self, h: PlantHandle):
        def f(x, u):
            self.restore(h)
            self._set_x(x)
            try:
                y = self._advance(u)
            except ValueError:
                y = np.full(self.ny, np.nan)
            self._cur = None
            return y
        return f

    def linearise(self, h: PlantHandle, u: np.ndarray, centred: bool | None = None):
        """(y, dy/dx, dy/du) at (state of h, u) by finite differences of whole control periods."""
        t0 = time.perf_counter()
        y, Fx, Fu = fd_jacobian(self._f(h), self.state(h), np.asarray(u, float), self.eps_x, self.eps_u,
                                centred=self.centred if centred is None else centred, u_lo=0.0, u_hi=1.0)
        # a perturbed rollout the physics refused (NaN) gives no information: that column is zeroed
        Fx[~np.isfinite(Fx)] = 0.0
        Fu[~np.isfinite(Fu)] = 0.0
        self.lin_s += time.perf_counter() - t0
        return y, Fx, Fu


# ------------------------------------------------------------------------------------------ iLQR


@dataclasses.dataclass
class ILQRResult:
    U: np.ndarray                # (H, nu) optimised controls
    X: np.ndarray                # (H + 1, nx) states of the final rollout
    Y: np.ndarray                # (H, ny) outputs
    handles: list                # H + 1 handles of the final rollout
    cost: float
    costs: list                  # cost after each iteration (first: the initial rollout)
    K: np.ndarray                # (H, nu, nx) feedback gains of the last backward pass
    iterations: int
    mu: float                    # regularisation at the end


def trajectory_cost(Y: np.ndarray, U: np.ndarray, Yref: np.ndarray, Uref: np.ndarray, wy: np.ndarray,
                    wu: np.ndarray) -> float:
    """sum_k 0.5 |y_k - yref_k|^2_wy + 0.5 |u_k - uref_k|^2_wu (wy, wu: (ny,) / (nu,) or per stage (H, .))."""
    ey = Y - Yref
    eu = U - Uref
    return float(0.5 * np.sum(wy * ey * ey) + 0.5 * np.sum(wu * eu * eu))


def rollout(dyn, h0, U: np.ndarray, Xbar=None, K=None, kff=None, alpha: float = 1.0, lo=0.0, hi=1.0,
            handles_into: list | None = None):
    """Roll `dyn` from h0 with U (or the iLQR policy u = clip(U + alpha k + K (x - xbar))). Returns
    (U used, X (H+1, nx), Y (H, ny), handles) or raises FloatingPointError."""
    H = U.shape[0]
    h = h0
    X = [dyn.state(h0)]
    Ys, Us, hs = [], [], [h0]
    for k in range(H):
        u = U[k]
        if K is not None:
            u = np.clip(u + alpha * kff[k] + K[k] @ (X[-1] - Xbar[k]), lo, hi)
        into = handles_into[k + 1] if handles_into is not None else None
        if into is not None and into is h:
            into = None
        h, y = dyn.step(h, u, into) if isinstance(dyn, PlantDynamics) else dyn.step(h, u)
        Us.append(u)
        Ys.append(y)
        X.append(dyn.state(h))
        hs.append(h)
    return np.array(Us), np.array(X), np.array(Ys), hs


def ilqr(dyn, h0, U0: np.ndarray, Yref: np.ndarray, Uref: np.ndarray, wy: np.ndarray, wu: np.ndarray,
         lo: float | np.ndarray = 0.0, hi: float | np.ndarray = 1.0, iterations: int = 10, mu0: float = 1e-6,
         mu_min: float = 1e-8, mu_max: float = 1e10, alphas=(1.0, 0.5, 0.25, 0.1, 0.03), tol: float = 1e-9,
         initial=None, log: Callable[[str], None] | None = None, relinearise: int = 1) -> ILQRResult:
    """Box-constrained iLQR from state handle h0 with initial controls U0 (H, nu).

    Cost: `trajectory_cost` (wy / wu broadcast per stage). `initial`: (U, X, Y, handles) of a rollout of U0
    already made (saves one rollout). `relinearise` n: the Jacobians are recomputed on every n-th
    iteration only (in between: Gauss-Newton steps around the new rollout with the last Jacobians, cheap
    where linearising dominates). Stops after `iterations` backward passes, or when the relative
    improvement falls under `tol`."""
    U0 = np.clip(np.asarray(U0, float), lo, hi)
    H, nu = U0.shape
    wy = np.broadcast_to(np.asarray(wy, float), Yref.shape)
    wu = np.broadcast_to(np.asarray(wu, float), Uref.shape)
    lo_v = np.broadcast_to(np.asarray(lo, float), (nu,))
    hi_v = np.broadcast_to(np.asarray(hi, float), (nu,))
    U, X, Y, hs = initial if initial is not None else rollout(dyn, h0, U0, lo=lo, hi=hi)
    cost = trajectory_cost(Y, U, Yref, Uref, wy, wu)
    costs = [cost]
    nx = X.shape[1]
    mu = mu0
    release = getattr(dyn, "release", None)     # handles of discarded rollouts go back to the dynamics' pool
    K = np.zeros((H, nu, nx))
    it = 0
    for it in range(1, iterations + 1):
        if (it - 1) % max(1, relinearise) == 0:
            lin = [dyn.linearise(hs[k], U[k]) for k in range(H)]
        # backward pass (retried with more regularisation when Quu is not positive definite)
        while True:
            ok = True
            Vx = np.zeros(nx)
            Vxx = np.zeros((nx, nx))
            kff = np.zeros((H, nu))
            K = np.zeros((H, nu, nx))
            dV = 0.0
            for k in range(H - 1, -1, -1):
                _y, Fx, Fu = lin[k]
                gy = wy[k] * (Y[k] - Yref[k])
                gy[:nx] += Vx
                Hy_Fx = wy[k][:, None] * Fx
                Hy_Fx[:nx] += Vxx @ Fx[:nx]
                Hy_Fu = wy[k][:, None] * Fu
                Hy_Fu[:nx] += Vxx @ Fu[:nx]
                Qx = Fx.T @ gy
                Qu = Fu.T @ gy + wu[k] * (U[k] - Uref[k])
                Qxx = Fx.T @ Hy_Fx
                Quu = Fu.T @ Hy_Fu + np.diag(wu[k])
                Qux = Fu.T @ Hy_Fx
                Quu_r = 0.5 * (Quu + Quu.T) + mu * np.eye(nu)
                try:
                    du, free, L = box_qp(Quu_r, Qu, lo_v - U[k], hi_v - U[k], x0=kff[k + 1] if k + 1 < H else None)
                except np.linalg.LinAlgError:
                    ok = False
                    break
                Kk = np.zeros((nu, nx))
                if L is not None:
                    Kk[free] = -np.linalg.solve(L.T, np.linalg.solve(L, Qux[free]))
                kff[k], K[k] = du, Kk
                dV += du @ Qu + 0.5 * du @ Quu @ du
                Vx = Qx + Kk.T @ Quu @ du + Kk.T @ Qu + Qux.T @ du
                Vxx = Qxx + Kk.T @ Quu @ Kk + Kk.T @ Qux + Qux.T @ Kk
                Vxx = 0.5 * (Vxx + Vxx.T)
            if ok:
                break
            mu = max(mu * 10.0, 1e-6)
            if mu > mu_max:
                break
        if not ok:
            break
        # forward pass with line search on the true cost
        accepted = False
        for a in alphas:
            try:
                Un, Xn, Yn, hn = rollout(dyn, h0, U, Xbar=X, K=K, kff=kff, alpha=a, lo=lo, hi=hi)
            except FloatingPointError:
                continue
            cn = trajectory_cost(Yn, Un, Yref, Uref, wy, wu)
            if cn < cost:
                accepted = True
                break
            if release is not None:
                release(hn[1:])
        if log:
            log(f"ilqr it {it}: cost {cost:.6g} -> {cn if accepted else float('nan'):.6g} alpha {a if accepted else 0} "
                f"mu {mu:.1e} expected {dV:.3g}")
        if not accepted:
            mu = min(max(mu * 10.0, 1e-6), mu_max)
            costs.append(cost)
            if mu >= mu_max:
                break
            continue
        rel = (cost - cn) / max(abs(cost), 1e-300)
        if release is not None:
            release(hs[1:])
        U, X, Y, hs, cost = Un, Xn, Yn, hn, cn
        costs.append(cost)
        mu = max(mu / 3.0, mu_min)
        if rel < tol:
            break
    return ILQRResult(U=U, X=X, Y=Y, handles=hs, cost=cost, costs=costs, K=K, iterations=it, mu=mu)


def lqr_gains(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, H: int) -> list[np.ndarray]:
    """Finite-horizon discrete LQR for the stage structure `ilqr` uses (cost sum_k 0.5 x_{k+1}'Q x_{k+1} +
    0.5 u_k'R u_k, k = 0..H-1): gains K_k with u_k = -K_k x_k (Riccati; for tests of `ilqr`)."""
    P = np.zeros_like(np.asarray(Q, float))
    Ks = []
    for _ in range(H):
        S = Q + P
        Kk = np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)
        Ks.append(Kk)
        P = A.T @ S @ (A - B @ Kk)
    return Ks[::-1]
