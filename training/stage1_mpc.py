"""A receding-horizon iLQR teacher for Stage 1 (issue 6): it optimises the tracking cost through the real
plant (`training.trajopt.PlantDynamics`, finite differences of whole 5 ms control periods of
`MujocoPlant`), indexed by the reference clock, so it keeps the reference cadence by construction.

Each control period from the live state: warm-start controls (the previous solution shifted by one
period), `iterations` box-constrained iLQR iterations over a `horizon_s` window, apply the first control
through `PlantStage1Env.step` (no pelvis support), repeat. Linearisations of the window's stages are reused
from the previous period (shifted) and refreshed every `refresh` periods per stage (stage k is
re-linearised when (k + period) % refresh == 0, the new last stage always), a real-time-iteration style
saving of ~refresh x.

Cost per stage k (time t + (k + 1) dt), 0.5 sum (e / scale)^2 over:
  the eval's 7 joint angles (pelvis tilt, hips, knees, ankles) vs the tracked reference (`--reference
  fitted`: `training.reference_fit`'s reference fitted to the model's feet, on the env's floor as
  `PlantStage1Env.set_start_reference` puts it; `original`: the env's own), their velocities, pelvis
  height, forward speed and position, right / left vertical GRF vs the measured GRF (BW), and the
  excitations vs the reference CMC excitations (a prior and the effort term). The terminal stage is
  weighted `terminal` x. Scales in `MpcWeights`.

Metrics (`walk_metrics_clock`): as `afo-train eval stage1` computes them: joint RMSE at clock time against
the ORIGINAL reference (mean over the 7 joints) and the correlation of the clock-phase-binned (50 bins)
right vertical GRF with the measured one, over the samples walked (no fall); starts from the original
reference state at phase 0 (`--start phase0`) or at a reset seed's random phase (`--start 100`).

`python -m training.stage1_mpc --seconds 10 --out runs/mpc/phase0` (resumable: a checkpoint every
`--checkpoint-every` periods in `--out`; records `teacher.npz`: observations, controls, reference time,
per period the plant state x0 the plan started from (`PlantDynamics.state`: qpos, qvel, muscle act) and
the plan's first-stage feedback gain K0 = `ILQRResult.K[0]` (float32, (18, nx); u ~ clip(u0 + K0 (x - x0)),
what `training.stage1_distill` labels perturbed states with), the metrics in `report.json`, with wall and CPU seconds per period). Slow: on the shared 2-core VM ~0.36 CPU s
per 5 ms period at a 0.2 s horizon, ~0.6 at the default 0.3 s (one iteration, refresh 1), so a 10 s walk is
~20 CPU minutes. The defaults walk 10 s from phase 0 without support at 1.64 deg clock RMSE and vGRF corr
0.935 (22 Dec record run, 1137 CPU s; grf_bw 0.2: 1.46 deg, corr 0.88; BENCHMARKS `## training_stage1`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from training.trajopt import PlantDynamics, ilqr

DEFAULT_CONFIG = "training/configs/stage1_bc_balance_fitted.yaml"


@dataclasses.dataclass(frozen=True)
class MpcWeights:
    """Scales of the cost terms (an error of one scale costs 0.5)."""
    angle_deg: float = 2.0            # the 7 eval joints
    tilt_deg: float = 0.5             # pelvis tilt (one of them) on its own (2: the torso pitches off in ~1 s)
    velocity_dps: float = 30.0        # their angular velocities
    pelvis_ty_m: float = 0.01
    pelvis_vx_mps: float = 0.03       # (0.1 with tx 0.05: the walker falls behind the clock, 1.1 m in 2 s)
    pelvis_tx_m: float = 0.01
    grf_bw: float = 0.1               # right / left vertical GRF vs the measured one (0.2: corr 0.88 over 10 s)
    excitation: float = 0.5           # u vs the reference CMC excitations
    terminal: float = 1.0             # the last stage x this

    @classmethod
    def from_spec(cls, spec: str | None) -> MpcWeights:
        """'field=value;field=value' (unknown field: ValueError naming it)."""
        if not spec:
            return cls()
        kw = {}
        names = {f.name for f in dataclasses.fields(cls)}
        for it in spec.split(";"):
            k, sep, v = it.partition("=")
            k = k.strip()
            if not sep or k not in names:
                raise ValueError(f"MPC weights: 'field=value' with field in {sorted(names)}, got {it!r}")
            kw[k] = float(v)
        w = cls(**kw)
        for f in dataclasses.fields(w):
            if not getattr(w, f.name) > 0:
                raise ValueError(f"MPC weights: {f.name} must be > 0, got {getattr(w, f.name)}")
        return w


@dataclasses.dataclass(frozen=True)
class MpcOptions:
    horizon_s: float = 0.3             # 0.2 s: falls behind the clock and tips (BENCHMARKS training_stage1, MPC)
    iterations: int = 1
    refresh: int = 1
    reference: str = "fitted"          # fitted | original
    mu0: float = 1e-3

    def __post_init__(self):
        if self.refresh > 1 and self.iterations > 1:
            raise ValueError(f"MPC options: refresh {self.refresh} > 1 runs one iLQR iteration per period (the "
                             f"shifted linearisations are only valid for it); set iterations 1 or refresh 1, got "
                             f"iterations {self.iterations}")
        if self.iterations < 1 or self.refresh < 1 or not self.horizon_s > 0:
            raise ValueError(f"MPC options: iterations and refresh must be >= 1 and horizon_s > 0, got {self}")


def make_env(config: str = DEFAULT_CONFIG):
    from training.config import load_config
    from training.envs_plant import PlantStage1Env

    cfg = load_config(config).env
    cfg = dataclasses.replace(cfg, random_init_phase=False, residual_scale=0.0, max_episode_s=1e9)
    return PlantStage1Env(cfg)


class MpcTeacher:
    """Receding-horizon iLQR on a `PlantStage1Env` (see the module doc). `act()` plans from the env's live
    state and returns the first control; the env is left in that state (call env.step(u) after)."""

    def __init__(self, env, weights: MpcWeights = MpcWeights(), options: MpcOptions = MpcOptions(), log=None):
        self.env, self.w, self.o, self.log = env, weights, options, log
        self.dyn = PlantDynamics(env)
        self.dt = float(env.cfg.control_dt)
        self.H = max(2, int(round(options.horizon_s / self.dt)))
        c = env.coords
        self._ang = c.qadr[env._ang]
        self._angv = c.dadr[env._ang]
        self._ty = c.qadr[c.index("pelvis_ty")]
        self._tx = c.qadr[c.index("pelvis_tx")]
        self._vx = c.dadr[c.index("pelvis_tx")]
        nq = self.dyn.nq
        if options.reference == "fitted":
            from training.reference_fit import fit_reference

            fitted = fit_reference(env.model, env.ref).reference
            keep = env._start
            env.set_start_reference(fitted)
            self._track = env._start
            env._start = keep
        elif options.reference == "original":
            self._track = env.reference_state
        else:
            raise ValueError(f"MPC reference must be 'fitted' or 'original', got {options.reference!r}")
        ny = self.dyn.ny
        wy = np.zeros(ny)
        wy[self._ang] = 1.0 / np.deg2rad(weights.angle_deg) ** 2
        wy[c.qadr[c.index("pelvis_tilt")]] = 1.0 / np.deg2rad(weights.tilt_deg) ** 2
        wy[nq + self._angv] = 1.0 / np.deg2rad(weights.velocity_dps) ** 2
        wy[self._ty] = 1.0 / weights.pelvis_ty_m ** 2
        wy[self._tx] = 1.0 / weights.pelvis_tx_m ** 2
        wy[nq + self._vx] = 1.0 / weights.pelvis_vx_mps ** 2
        wy[-2:] = 1.0 / weights.grf_bw ** 2
        self.wy = np.tile(wy, (self.H, 1))
        self.wy[-1] *= weights.terminal
        self.wu = np.full((self.H, self.dyn.nu), 1.0 / weights.excitation ** 2)
        self.bw_ref = float(env.ref.body_weight_n)
        self.U = None
        self.last_handles = None
        self._lin = None
        self.period = 0
        self.plan_s = 0.0
        self.last_x0 = None                # state the last plan started from (dyn.state of its first handle)
        self.last_K0 = None                # its first-stage feedback gain res.K[0] (nu, nx), float32

    def references(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(Yref (H, ny), Uref (H, nu)) of the window starting at env time t."""
        nq, ny = self.dyn.nq, self.dyn.ny
        Y = np.zeros((self.H, ny))
        Ur = np.zeros((self.H, self.dyn.nu))
        c = self.env.coords
        for k in range(self.H):
            tk = t + (k + 1) * self.dt
            q, qd = self._track(tk)
            Y[k, c.qadr] = q
            Y[k, nq + c.dadr] = qd
            gr, gl = self.env.ref.grf(tk)
            Y[k, -2] = gr[1] / self.bw_ref
            Y[k, -1] = gl[1] / self.bw_ref
            Ur[k] = self.env.ref.excitations(t + k * self.dt)
        return Y, Ur

    def breakdown(self) -> dict[str, float]:
        """The last plan's cost by term (angles, velocities, pelvis ty / tx / vx, GRF, excitations)."""
        res, (Yref, Uref) = self.last, self._last_refs
        e = self.wy * (res.Y - Yref) ** 2 * 0.5
        nq = self.dyn.nq
        return {"angles": float(e[:, self._ang].sum()), "velocities": float(e[:, nq + self._angv].sum()),
                "pelvis_ty": float(e[:, self._ty].sum()), "pelvis_tx": float(e[:, self._tx].sum()),
                "pelvis_vx": float(e[:, nq + self._vx].sum()), "grf": float(e[:, -2:].sum()),
                "excitation": float(0.5 * np.sum(self.wu * (res.U - Uref) ** 2))}

    def _linearise(self, hs, U, fn):
        """Linearisations of the window: refreshed where due (see module doc), else the previous, shifted."""
        old = self._lin
        lin = []
        for k in range(self.H):
            due = old is None or k + 1 >= len(old) or (k + self.period) % max(1, self.o.refresh) == 0
            lin.append(fn(hs[k], U[k]) if due else old[k + 1])
        return lin

    def act(self) -> np.ndarray:
        env, dyn = self.env, self.dyn
        t0 = time.perf_counter()
        h0 = dyn.save()
        Yref, Uref = self.references(env.t)
        if self.U is None:
            self.U = Uref.copy()
        lin_fn = dyn.linearise
        if self.o.refresh > 1:
            cache = {"first": True}

            def lin_cached(h, u, _c=cache):
                # the first call of each iteration builds the whole window's list; later calls read it
                if _c.get("first"):
                    _c["list"] = self._linearise(_c["hs"], _c["U"], lin_fn)
                    _c["first"] = False
                    _c["k"] = 0
                v = _c["list"][_c["k"]]
                _c["k"] += 1
                return v
            from training import trajopt

            U0, X0, Y0, hs0 = trajopt.rollout(dyn, h0, self.U)
            cache.update(hs=hs0, U=U0)
            dyn.linearise = lin_cached
            try:
                res = ilqr(dyn, h0, self.U, Yref, Uref, self.wy, self.wu, iterations=1, mu0=self.o.mu0,
                           initial=(U0, X0, Y0, hs0))
            finally:
                dyn.linearise = lin_fn
            self._lin = cache["list"]
        else:
            res = ilqr(dyn, h0, self.U, Yref, Uref, self.wy, self.wu, iterations=self.o.iterations, mu0=self.o.mu0)
        dyn.restore(h0)
        if self.last_handles is not None:
            dyn.release(self.last_handles)
        self.last_handles = [h0] + list(res.handles[1:])
        self._last_refs = (Yref, Uref)
        self.U = np.vstack([res.U[1:], res.U[-1:]])
        self.last = res
        # local feedback of the plan around its start: u(x0 + d) ~ clip(u0 + K0 d) (first order; clamped
        # controls have zero rows), what `training.stage1_distill` labels perturbed states with
        self.last_x0 = dyn.state(h0).copy()
        self.last_K0 = np.asarray(res.K[0], dtype=np.float32).copy()
        self.period += 1
        self.plan_s += time.perf_counter() - t0
        return res.U[0].copy()


def walk_metrics_clock(env, q: np.ndarray, q_ref: np.ndarray, phase: np.ndarray, grf_r: np.ndarray) -> dict:
    """The eval's Stage 1 numbers from recorded samples: per-joint / mean clock RMSE (deg) and the
    vGRF correlation of 50 clock-phase bins with the measured right vGRF (as `evaluate_stage1`)."""
    from training.evaluate import _phase_bins
    from training.observations import HUMAN_ANGLE_JOINTS

    if len(q) == 0:
        return {"joint_rmse_deg": None, "grf_vertical_corr": None}
    per = {j: float(np.rad2deg(np.sqrt(np.mean((q[:, i] - q_ref[:, i]) ** 2)))) for i, j in enumerate(HUMAN_ANGLE_JOINTS)}
    grid = np.linspace(0, 1, 50, endpoint=False)
    meas = np.array([env.ref.at_phase(p).grf_r[1] for p in grid])
    bins = _phase_bins(phase, grf_r)
    ok = np.isfinite(bins)
    corr = float(np.corrcoef(bins[ok], meas[ok])[0, 1]) if ok.sum() > 5 and np.std(bins[ok]) > 0 else float("nan")
    return {"joint_rmse_deg": float(np.mean(list(per.values()))), "joint_rmse_deg_per_joint": per,
            "grf_vertical_corr": corr, "bins_filled": int(ok.sum())}


def run(out: str | Path, seconds: float, start: str = "phase0", weights: MpcWeights = MpcWeights(),
        options: MpcOptions = MpcOptions(), config: str = DEFAULT_CONFIG, checkpoint_every: int = 100,
        log=print) -> dict:
    """Walk the MPC teacher `seconds` from `start` ('phase0' or a reset seed), record and report (resumes
    from `out/checkpoint.npz`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = make_env(config)
    if start == "phase0":
        env.reset(seed=0)
    else:
        env.cfg = dataclasses.replace(env.cfg, random_init_phase=True)
        env.reset(seed=int(start))
        env.cfg = dataclasses.replace(env.cfg, random_init_phase=False)
    teacher = MpcTeacher(env, weights, options)
    rec = {k: [] for k in ("obs", "u", "t", "q", "q_ref", "phase", "grf_r", "grf_l", "cost", "x0", "K0")}
    ck = out / "checkpoint.npz"
    wall0 = cpu0 = 0.0
    fell = False
    if ck.is_file():
        z = np.load(ck, allow_pickle=False)
        d, m, p = env.data, env.model, env.plant
        d.qpos[:], d.qvel[:], d.act[:], d.ctrl[:] = z["qpos"], z["qvel"], z["act"], z["ctrl"]
        d.qacc_warmstart[:] = z["qacc_warmstart"]
        d.time = float(z["time"])
        m.site_pos[teacher.dyn.sites] = z["site_pos"]
        m.actuator_biasprm[teacher.dyn.dampers, 2] = z["bias"]
        p._steps, p.time = int(z["plant_steps"]), float(z["plant_time"])
        p.foot_forces[:] = z["foot_forces"]
        env.t, env.steps = float(z["env_t"]), int(z["env_steps"])
        import mujoco

        mujoco.mj_forward(m, d)
        teacher.U = z["U"]
        teacher.period = int(z["period"])
        missing = [k for k in rec if "rec_" + k not in z]
        if missing:
            raise ValueError(f"{ck}: checkpoint without rec_{missing[0]} (written before x0 / K0 were recorded); "
                             f"start a new --out")
        for k in rec:
            rec[k] = list(z["rec_" + k])
        wall0 = float(z["wall"])
        cpu0 = float(z["cpu"]) if "cpu" in z else float("nan")
        log(f"resumed at {env.steps * env.cfg.control_dt:.3f} s")
    t_start = time.perf_counter() - wall0
    c_start = time.process_time() - cpu0
    n_total = int(round(seconds / env.cfg.control_dt))
    obs = env.observation()
    while env.steps < n_total:
        try:
            u = teacher.act()
        except FloatingPointError as exc:
            log(f"plan failed: {exc}")
            fell = True
            break
        rec["obs"].append(np.asarray(obs, dtype=np.float32))
        rec["u"].append(u)
        rec["t"].append(env.t)
        rec["cost"].append(teacher.last.cost)
        rec["x0"].append(teacher.last_x0)
        rec["K0"].append(teacher.last_K0)
        try:
            obs, _r, term, _tr, _info = env.step(u)
        except ValueError as exc:
            log(f"step failed: {exc}")
            fell = True
            break
        if term:
            fell = True
            break
        q_ref, _ = env.reference_state(env.t)
        rec["q"].append(env.q()[env._ang])
        rec["q_ref"].append(q_ref[env._ang])
        rec["phase"].append(float(env.ref.phase(env.t)))
        gr, gl = env.grf()
        rec["grf_r"].append(gr[1])
        rec["grf_l"].append(gl[1])
        if env.steps % 20 == 0:
            m = walk_metrics_clock(env, np.array(rec["q"]), np.array(rec["q_ref"]), np.array(rec["phase"]),
                                   np.array(rec["grf_r"]))
            log(f"t {env.steps * env.cfg.control_dt:.2f} s  rmse {m['joint_rmse_deg']:.2f}  corr "
                f"{m['grf_vertical_corr']:.3f}  cost {teacher.last.cost:.4g}  wall {time.perf_counter() - t_start:.0f} s"
                f"  pelvis {env.sim.pelvis_height():.3f}  lag {float(q_ref[env._tx] - env.q()[env._tx]):.3f} m  "
                + " ".join(f"{k} {v:.3g}" for k, v in teacher.breakdown().items()))
        if checkpoint_every and env.steps % checkpoint_every == 0:
            d, mm, p = env.data, env.model, env.plant
            np.savez(ck, qpos=d.qpos, qvel=d.qvel, act=d.act, ctrl=d.ctrl, qacc_warmstart=d.qacc_warmstart,
                     time=d.time, site_pos=mm.site_pos[teacher.dyn.sites], bias=mm.actuator_biasprm[teacher.dyn.dampers, 2],
                     plant_steps=p._steps, plant_time=p.time, foot_forces=p.foot_forces, env_t=env.t,
                     env_steps=env.steps, U=teacher.U, period=teacher.period, wall=time.perf_counter() - t_start,
                     cpu=time.process_time() - c_start,
                     **{"rec_" + k: np.array(v) for k, v in rec.items()})
    wall = time.perf_counter() - t_start
    cpu = time.process_time() - c_start
    walked = len(rec["q"]) * env.cfg.control_dt
    metrics = walk_metrics_clock(env, np.array(rec["q"]), np.array(rec["q_ref"]), np.array(rec["phase"]),
                                 np.array(rec["grf_r"]))
    report = {"start": start, "seconds": seconds, "seconds_walked": walked, "fell": fell, **metrics,
              "weights": dataclasses.asdict(weights), "options": dataclasses.asdict(options), "config": config,
              "wall_s": wall, "periods": len(rec["u"]), "wall_s_per_period": wall / max(1, len(rec["u"])),
              "cpu_s": cpu, "cpu_s_per_period": cpu / max(1, len(rec["u"])),
              "plant_control_periods_simulated": teacher.dyn.n_steps, "linearise_s": teacher.dyn.lin_s}
    np.savez_compressed(out / "teacher.npz", **{k: np.array(v) for k, v in rec.items()})
    (out / "report.json").write_text(json.dumps(report, indent=1, allow_nan=True).replace("NaN", "null"))
    log(json.dumps({k: v for k, v in report.items() if k != "joint_rmse_deg_per_joint"}))
    return report


def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.stage1_mpc", description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--start", default="phase0", help="phase0 or a reset seed (random start phase)")
    ap.add_argument("--horizon", type=float, default=MpcOptions.horizon_s)
    ap.add_argument("--iterations", type=int, default=MpcOptions.iterations)
    ap.add_argument("--refresh", type=int, default=MpcOptions.refresh)
    ap.add_argument("--reference", default=MpcOptions.reference, choices=("fitted", "original"))
    ap.add_argument("--weights", default=None, help="MpcWeights 'field=value;...'")
    ap.add_argument("--config", default=DEFAULT_CONFIG)
    ap.add_argument("--checkpoint-every", type=int, default=100)
    a = ap.parse_args(argv)
    if a.start != "phase0" and not a.start.isdigit():
        ap.error("--start: phase0 or a non-negative integer seed")
    opts = MpcOptions(horizon_s=a.horizon, iterations=a.iterations, refresh=a.refresh, reference=a.reference)
    run(a.out, a.seconds, a.start, MpcWeights.from_spec(a.weights), opts, a.config, a.checkpoint_every,
        log=lambda s: print(s, flush=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
