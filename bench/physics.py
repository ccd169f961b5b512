"""Physics speed: our MuJoCo plant beside OpenSim 4.6 forward dynamics of gait10dof18musc, in one run.

    python -m bench.physics [--quick]

Ours (single thread, one process), all on the same model (scaled 9-DOF human + orthosis, soleus -87.5 %),
MujocoPlant's default kinematic moving path points unless a row says `joints` (the slide-joint model);
`rows` in the JSON names the driver, dt, path points and step loop of each:
  * `realtime_factor` (`_cpu`: per process CPU second; since 22 Dec round 3, `realtime_factor_config` says
    what it is): the full plant - MuJoCo + Hunt-Crossley feet + EFM cuff + pneumatic actuator (firing in
    30-60 % of the cycle) - driven by driver (b)'s speed configuration, the HIL's fast default
    `hil_sim.balance_driver.fast_balance_driver` (muscles only, no pelvis support, control every 5 ms, the
    whole control law in the C step loop, solver "adaptive"), on the physics-only model
    (`MujocoPlant(visual=False)`, bitwise the full model's dynamics); `..._speed_config_full_model`: the same
    on the full model. `realtime_factor_exact` (the headline of round 2): every 2.5 ms, exact solver
    (`hil_sim.muscle_solver.compile_balance_driver`, bitwise the Python driver); `realtime_factor_fast`: the
    same with `solver="fast"`;
    `realtime_factor_fast_control_5ms`: fast, the driver called every 5 ms (opt-in `control_dt=0.005`);
    `realtime_factor_fast_20_iterations`: fast with 20 FISTA iterations (opt-in `BalanceGains(iterations=20)`).
  * `realtime_factor_tracking` (the headline before): driver (b) as the CMC-like tracking controller
    `hil_sim.drivers.TrackingDriver` (MuJoCo inverse dynamics of its healthy internal model, muscles by
    static optimisation, pelvis residuals; every 5 ms) with its C solver (`TrackingGains.solver="c"`);
    `..._full_numpy`: the same with the numpy solver (before), `..._full_joints`: on the slide-joint model.
  * `realtime_factor_physics`: the same plant with the cheap `SpringTrackingDriver` (the physics alone;
    `..._physics_only_model`: on the physics-only model),
    dt 2.5 ms, whole steps in C (`hil_sim.plant_kernel.StepLoop`); `..._physics_python_loop`: the
    plant's Python step loop (bitwise the same numbers); `..._physics_joints`: the slide-joint model (the
    default before); `..._physics_dt5ms`: a 5 ms step (`ModelVariant(timestep=0.005)`).
    `equivalence` compares each configuration with the slide-joint one over 20 s (joint RMSE, GRF, overlap).
  * `realtime_factor_hybrid` (`_joints`): the HIL demo's human, `hil_sim.hybrid_driver.AnkleMuscleDriver`.
  * `realtime_factor_standing`: the same plant standing, joints held by springs (`PoseHoldDriver`),
    muscles passive - the scenario OpenSim runs, so `ratio_standing_vs_opensim` is like for like.
  * `realtime_factor_raw_mujoco` (`_joints`): bare `mj_step` on the same compiled model (no Python forces).
  * `balance_driver`: driver (b) `hil_sim.balance_driver.BalanceDriver` (walks without pelvis support):
    30 s walks and timed runs with its muscle code as before (numpy), as shipped (compiled muscle laws
    and excitations), with `hil_sim.muscle_solver.torques_to_activations` (`balance_solver`), and with
    its whole muscle mapping in C (`hil_sim.muscle_solver.accelerate_balance_driver`).
  * `profile_us_per_step`: mj_step1 / contact pass / driver / actuator / mj_step2 / Python glue.
OpenSim (`opensim_realtime_factor`): `subject01.osim` (lumbar locked: 9 DOF, 18 Millard muscles,
passive), the same three spheres per foot and Table I `HuntCrossleyForce`, hip/knee/ankle and pelvis
tx/tilt held by `SpringGeneralizedForce`s like ours, `osim.Manager` (RK-Merson, accuracy 1e-3).
`interleaved`: our plants and OpenSim timed again in alternating chunks (1 s of each of ours, 0.1 s of
OpenSim, 8 rounds), so that a load change on a shared machine hits both sides alike: its ratios are the
ones to quote on a loaded machine. `realtime_factor_per_cpu_s`: sim seconds per process CPU second.
The timed loops step 20 physics steps per `plant.step` call and set the actuator command from the driver's
gait phase between calls (`_gait_phase`, the value `truth().gait_phase` has); one BLAS thread.
Last line: one JSON object.
"""

from __future__ import annotations

import os

# single-threaded means one thread: OpenBLAS's worker threads (numpy's BLAS, started by the first
# matrix product of a driver's setup) spin on the second core and count in the process CPU time
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from hil_sim.contact import HuntCrossleyParams  # noqa: E402
from hil_sim.drivers import LEG_DOFS  # noqa: E402
from hil_sim.model import FOOT_SPHERES, SUBJECT01_SEGMENTS, ModelVariant  # noqa: E402
from hil_sim.physics_plant import MujocoPlant, PoseHoldDriver, SpringTrackingDriver  # noqa: E402

HOLD_PELVIS = ("pelvis_tx", "pelvis_tilt")     # held upright; the vertical is left to the feet
OSIM_MODEL = Path(os.environ.get("AFO_OSIM_DIR", Path(__file__).resolve().parents[1] / "hil_sim" / "assets" / "gait10dof18musc" / "osim")) / "subject01.osim"


def _gait_phase(plant: MujocoPlant) -> float:
    """`plant.truth().gait_phase` (the same expression) without building the whole SensorTruth (~25 us,
    ~1.3 us per physics step at 20 steps per call: harness cost, not physics)."""
    fn = getattr(plant.driver, "phase", None)
    return float(fn(plant.time)) if callable(fn) else (plant.time % plant.gait_period_s) / plant.gait_period_s


def _assist_pattern(plant: MujocoPlant) -> None:
    plant.set_actuator_command(1.0 if 0.3 < _gait_phase(plant) < 0.6 else 0.0)


def time_plant(plant: MujocoPlant, sim_seconds: float, chunk_s: float = 0.05) -> dict:
    """Wall (and process CPU) time of `sim_seconds` of simulation, actuator on in 30-60 % of the cycle."""
    n_chunk = max(1, int(round(chunk_s / plant.dt)))
    n = max(1, int(round(sim_seconds / (n_chunk * plant.dt))))
    c0 = time.process_time()
    t0 = time.perf_counter()
    for _ in range(n):
        _assist_pattern(plant)
        plant.step(n_chunk)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    sim = n * n_chunk * plant.dt
    return {"sim_s": sim, "wall_s": wall, "cpu_s": cpu, "us_per_step": wall / (n * n_chunk) * 1e6,
            "rtf": sim / wall, "rtf_cpu": sim / cpu if cpu > 0 else None, "fallen": plant.fallen}


DEFAULT_PP = MujocoPlant.__init__.__defaults__[-1]      # MujocoPlant's default path points ("kinematic")


def _few_iterations():
    import dataclasses

    from hil_sim.balance_driver import BalanceGains

    return dataclasses.replace(BalanceGains(), iterations=20)


#: driver (b) gains with 20 instead of 60 FISTA iterations of the static optimisation (opt-in row)
FEW_ITERATIONS = _few_iterations()


def spring_plant(variant: ModelVariant, python_loop: bool = False, path_points: str = DEFAULT_PP,
                 visual: bool = True) -> MujocoPlant:
    """The reference spring walk (`SpringTrackingDriver`, vertical support 5000 N/m) on `variant`;
    `python_loop`: the plant's Python step loop instead of the C one (same numbers, the old speed);
    `path_points`: `MujocoPlant`'s option (default "kinematic"; "joints": the slide-joint model);
    `visual`: False steps the physics-only model (bitwise the same walk)."""
    probe = MujocoPlant(variant, path_points=path_points, visual=visual)
    plant = MujocoPlant(variant, driver=SpringTrackingDriver(probe.model, vertical_support=5000.0),
                        path_points=path_points, visual=visual)
    if python_loop:
        plant._loop = None
        plant.step_backend = "python"
    return plant


def hybrid_plant(variant: ModelVariant, path_points: str = DEFAULT_PP) -> MujocoPlant:
    """The HIL demo's human: `hil_sim.hybrid_driver.AnkleMuscleDriver` (Python driver, every step)."""
    from hil_sim.hybrid_driver import use_hybrid_driver

    plant = MujocoPlant(variant, path_points=path_points)
    use_hybrid_driver(plant)
    return plant


def profile_parts(plant: MujocoPlant, steps: int) -> dict:
    """Per-part cost (us per physics step) of the plant's Python step loop, each part timed on its own
    with perf_counter (adds ~0.1 us per part): mj_step1, contact pass (compiled), driver `act` + ctrl
    write, pneumatic actuator, mj_step2, the rest (counters, loop); mj_step1 includes the kinematic
    path-point pass (`PathPointMap.pre`/`post`, Python) on such a plant. Then the plant's own `step` (the C
    loop where available, one call per 20 steps) on the same plant. Spring walk, actuator pattern as in
    `time_plant`."""
    m, d, drv, act, kernel, pp = plant.model, plant.data, plant.driver, plant.actuator, plant._kernel, plant._pp
    if kernel is None:
        return {"error": "no compiled contact pass here"}
    pc = time.perf_counter
    acc = [0.0] * 6
    n_chunk = max(1, int(round(0.05 / plant.dt)))
    plant.reset()
    t_all = pc()
    for s in range(steps):
        if s % n_chunk == 0:
            _assist_pattern(plant)
        t0 = pc()
        if pp is not None:
            pp.pre(m, d)
        mujoco.mj_step1(m, d)
        if pp is not None:
            pp.post(m, d)
        t1 = pc()
        kernel.run()
        t2 = pc()
        if plant._steps % plant.control_every == 0:
            d.ctrl[plant._muscle_ctrl] = drv.act(m, d, plant.time)
        t3 = pc()
        if plant.has_orthosis:
            d.ctrl[plant._act_id] = act.step()
        t4 = pc()
        mujoco.mj_step2(m, d)
        t5 = pc()
        plant._steps += 1
        plant.time = plant._steps * plant.dt
        acc[0] += t1 - t0
        acc[1] += t2 - t1
        acc[2] += t3 - t2
        acc[3] += t4 - t3
        acc[4] += t5 - t4
    total = pc() - t_all
    acc[5] = total - sum(acc[:5])
    out = {k: round(v / steps * 1e6, 2) for k, v in zip(
        ("mj_step1", "contact_kernel", "driver", "actuator", "mj_step2", "python_glue"), acc)}
    out["python_loop_total"] = round(total / steps * 1e6, 2)
    plant.reset()
    r = time_plant(plant, steps * plant.dt, chunk_s=20 * plant.dt)
    out[f"{plant.step_backend}_loop_step_total"] = round(r["us_per_step"], 2)
    out["steps"] = steps
    return out


JOINTS = ("hip_flexion_r", "knee_angle_r", "ankle_angle_r", "hip_flexion_l", "knee_angle_l", "ankle_angle_l")


def _walk_record(plant: MujocoPlant, seconds: float) -> dict:
    """Walk `seconds` from reset, actuator pattern as in `time_plant`, sampled every 5 ms: joint angles,
    vertical GRF per foot (BW; peak / 95th percentile / mean after the first 0.5 s), deepest foot-sphere
    overlap (mm), lowest pelvis (m), fallen, finite, and (path-point joints only) the largest violation
    of a path-point coupling |s - P(q)| (m)."""
    m, d = plant.model, plant.data
    qadr = [m.joint(j).qposadr[0] for j in JOINTS]
    eqs = [i for i in range(m.neq) if m.eq_type[i] == mujoco.mjtEq.mjEQ_JOINT
           and "-P" in m.body(m.jnt_bodyid[m.eq_obj1id[i]]).name]
    n = max(1, int(round(0.005 / plant.dt)))
    q, g, depth, pelvis, viol = [], [], 0.0, np.inf, 0.0
    for k in range(int(round(seconds / 0.005))):
        if k % 10 == 0:
            _assist_pattern(plant)
        plant.step(n)
        q.append(d.qpos[qadr].copy())
        f = plant.grf()
        g.append((f[0, 1], f[1, 1]))
        depth = max(depth, float(np.max(plant._sphere_radii - d.geom_xpos[plant._sphere_geoms, 2])))
        pelvis = min(pelvis, float(d.xpos[plant._pelvis_body, 2]))
        for i in eqs:
            j1, j2 = m.eq_obj1id[i], m.eq_obj2id[i]
            c = m.eq_data[i, :5]
            x = d.qpos[m.jnt_qposadr[j2]] - m.qpos0[m.jnt_qposadr[j2]]
            s = d.qpos[m.jnt_qposadr[j1]] - m.qpos0[m.jnt_qposadr[j1]]
            viol = max(viol, abs(s - (c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * c[4]))))))
        if plant.fallen:
            break
    g = np.array(g)[100:] / plant.body_weight
    out = {"q": np.array(q), "grf_peak_bw": np.round(g.max(0), 2).tolist(),
           "grf_p95_bw": np.round(np.percentile(g, 95, axis=0), 2).tolist(),
           "grf_mean_bw": np.round(g.mean(0), 3).tolist(), "max_sphere_overlap_mm": round(depth * 1e3, 1),
           "min_pelvis_height_m": round(pelvis, 3), "fallen": plant.fallen, "walked_s": round(plant.time, 3),
           "finite": bool(np.isfinite(d.qpos).all())}
    if eqs:
        out["path_point_coupling_violation_max_m"] = round(float(viol), 4)
    return out


def compare_walks(ref: MujocoPlant, alt: MujocoPlant, seconds: float) -> dict:
    """Two configurations of one walk over `seconds`: joint-angle RMSE between them (deg, sampled every
    5 ms) and each one's `_walk_record` summary (`ref` = the default configuration)."""
    a, b = _walk_record(ref, seconds), _walk_record(alt, seconds)
    k = min(len(a["q"]), len(b["q"]))
    rmse = np.degrees(np.sqrt(np.mean((a.pop("q")[:k] - b.pop("q")[:k]) ** 2, axis=0)))
    return {"seconds": seconds, "joint_rmse_deg": dict(zip(JOINTS, np.round(rmse, 2).tolist())),
            "ref": a, "alt": b}


def path_point_length_error(seconds: float) -> dict:
    """How far the slide-joint model's musculotendon lengths are from those with its moving path points on
    their couplings: the hybrid walk on the default plant, every 5 ms its anatomical state copied into
    the kinematic-path-point model (`hil_sim.path_points`, exact couplings); max |difference| per muscle
    (mm) after the first 0.5 s."""
    from hil_sim.model import MUSCLES
    from hil_sim.path_points import reduced_model

    variant = ModelVariant.soleus(87.5)
    plant = hybrid_plant(variant, path_points="joints")
    red, pp = reduced_model(variant)
    dr = mujoco.MjData(red)
    m, d = plant.model, plant.data
    df = mujoco.MjData(m)                     # the default model's lengths at the same (current) qpos
    jmap = [(red.jnt_qposadr[j], red.jnt_dofadr[j], m.joint(red.joint(j).name).qposadr[0],
             m.joint(red.joint(j).name).dofadr[0]) for j in range(red.njnt)]
    worst = np.zeros(len(MUSCLES))
    n = max(1, int(round(0.005 / plant.dt)))
    for k in range(int(round(seconds / 0.005))):
        plant.step(n)
        if k < 100:
            continue
        for qr, vr, qf, vf in jmap:
            dr.qpos[qr], dr.qvel[vr] = d.qpos[qf], d.qvel[vf]
        pp.pre(red, dr)
        mujoco.mj_fwdPosition(red, dr)
        df.qpos[:] = d.qpos
        mujoco.mj_fwdPosition(m, df)
        worst = np.maximum(worst, np.abs(df.actuator_length[:len(MUSCLES)] - dr.actuator_length[:len(MUSCLES)]))
    return {"seconds": seconds, "driver": "AnkleMuscleDriver", "fallen": plant.fallen,
            "max_length_error_mm": {name: round(float(w) * 1e3, 1) for name, w in zip(MUSCLES, worst)}}


def time_raw(model: mujoco.MjModel, qpos: np.ndarray, steps: int) -> dict:
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_forward(model, d)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, d)
    wall = time.perf_counter() - t0
    return {"us_per_step": wall / steps * 1e6, "rtf": steps * model.opt.timestep / wall}


def time_walk(plant: MujocoPlant, sim_seconds: float, assist: bool = True) -> dict:
    """Like `time_plant` but stops at a fall; with the walking quality of a `BalanceDriver`: joint RMSE
    (deg, per leg joint, vs the reference at the driver's contact-driven reference time), right
    vertical GRF correlation with the measured one (same time base), GRF peak (BW), residual and
    reserve magnitudes (max |.|, N / N*m). `assist`: fire the orthosis actuator in 30-60 % of the cycle
    like the other rows (False: actuator off)."""
    drv = plant.driver
    c = drv.coords
    n_chunk = max(1, int(round(0.05 / plant.dt)))
    err, grf, meas = [], [], []
    res = res_max = 0.0
    wall = cpu = 0.0
    steps = 0
    while steps * plant.dt < sim_seconds - 1e-9 and not plant.fallen:
        if assist:
            _assist_pattern(plant)
        c0 = time.process_time()
        t0 = time.perf_counter()
        plant.step(n_chunk)
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        steps += n_chunk
        err.append((drv.reference_q(drv.t_ref) - plant.data.qpos[c.qadr])[drv._legs])
        grf.append(plant.grf()[0, 1] / plant.body_weight)
        meas.append(drv.reference.grf(drv.t_ref)[0][1] / drv.reference.body_weight_n)
        res = max(res, float(np.abs(drv.last_reserve).max()))
        res_max = max(res_max, float(np.abs(drv.last_residual).max()))
    rmse = np.degrees(np.sqrt(np.mean(np.square(err), axis=0))) if err else np.full(6, np.nan)
    corr = float(np.corrcoef(grf, meas)[0, 1]) if len(grf) > 10 else float("nan")
    sim = steps * plant.dt
    return {"seconds_walked": round(plant.time, 3), "fallen": plant.fallen, "sim_s": sim, "wall_s": wall,
            "rtf": sim / wall if wall > 0 else None, "us_per_step": wall / max(steps, 1) * 1e6,
            "rtf_cpu": sim / cpu if cpu > 0 else None,
            "joint_rmse_deg": round(float(np.mean(rmse)), 2),
            "joint_rmse_deg_per_joint": {k: round(float(v), 2) for k, v in zip(LEG_DOFS, rmse, strict=True)},
            "grf_vertical_corr": round(corr, 3), "grf_peak_bw": round(max(grf), 2) if grf else None,
            "max_reserve": round(res, 1), "max_residual": round(res_max, 1),
            "residual_scale": drv.residual_scale, "strikes": drv.phase_machine.strikes}


def balance_plant(variant: ModelVariant, residual_scale: float, gains=None, actuation: str = "muscle",
                  path_points: str = DEFAULT_PP, accelerate: bool = False, compiled: str | None = None,
                  control_dt: float = 0.0025) -> MujocoPlant:
    """The full plant driven by driver (b) `BalanceDriver` (default: muscles, healthy muscle model);
    `accelerate`: its muscle mapping in C (`hil_sim.muscle_solver.accelerate_balance_driver`);
    `compiled` ("exact" / "fast"): its whole control law in the C step loop
    (`hil_sim.muscle_solver.compile_balance_driver` with that solver; "exact" is bitwise `accelerate`);
    `control_dt`: the driver's control period (s; default 2.5 ms = every physics step)."""
    import dataclasses

    from hil_sim.balance_driver import BalanceDriver, BalanceGains

    probe = MujocoPlant(variant, path_points=path_points)
    gains = dataclasses.replace(gains or BalanceGains(), residual_scale=residual_scale)
    drv = BalanceDriver(probe.model, gains=gains, actuation=actuation, control_dt=control_dt,
                        healthy_strength={m: variant.strength(m) for m in variant.weakness})
    if accelerate:
        from hil_sim.muscle_solver import accelerate_balance_driver

        accelerate_balance_driver(drv, probe.model)
    if compiled is not None:
        from hil_sim.muscle_solver import compile_balance_driver

        compile_balance_driver(drv, probe.model, solver=compiled)
    return MujocoPlant(variant, driver=drv, path_points=path_points)


#: what `realtime_factor` measures (the JSON's `realtime_factor_config`)
SPEED_CONFIG = ("driver (b) speed configuration: hil_sim.balance_driver.fast_balance_driver (BalanceDriver every "
                "0.005 s, the paper's control period; whole control law in the C step loop; solver 'adaptive': "
                "the static optimisation on its rank-6-plus-diagonal structure, warm-started FISTA stopped on its "
                "projected-gradient step) "
                "on MujocoPlant(visual=False) (physics-only model: bitwise the full model's dynamics); healthy "
                "human + orthosis (actuator firing in 30-60 % of the cycle), Hunt-Crossley feet, EFM cuff")


def speed_plant(variant: ModelVariant, visual: bool = False, residual_scale: float = 0.0) -> MujocoPlant:
    """The headline plant: driver (b)'s speed configuration (`hil_sim.balance_driver.fast_balance_driver`)
    on the physics-only model (`visual=False`; True: the same on the full model)."""
    import dataclasses

    from hil_sim.balance_driver import BalanceGains, fast_balance_driver

    probe = MujocoPlant(variant, visual=visual)
    gains = dataclasses.replace(BalanceGains(), residual_scale=residual_scale)
    drv = fast_balance_driver(probe.model, gains=gains,
                              healthy_strength={m: variant.strength(m) for m in variant.weakness})
    return MujocoPlant(variant, driver=drv, visual=visual)


def opensim_forward(sim_seconds: float, pelvis_ty: float, accuracy: float = 1e-3,
                    hold: tuple[str, ...] = (), stiffness: float = 2000.0, damping: float = 100.0) -> dict:
    """OpenSim 4.6 forward dynamics of subject01 with Hunt-Crossley foot spheres (Table I), muscles passive.

    `hold`: coordinates given a SpringGeneralizedForce (stiffness N*m/rad or N/m, viscosity) to their
    initial value: the same pose-holding springs as our `PoseHoldDriver`.
    """
    osim, m, manager = _opensim_manager(pelvis_ty, accuracy, hold, stiffness, damping)
    t0 = time.perf_counter()
    final = manager.integrate(sim_seconds)
    wall = time.perf_counter() - t0
    m.realizePosition(final)
    return {"sim_s": sim_seconds, "wall_s": wall, "rtf": sim_seconds / wall, "accuracy": accuracy,
            "final_pelvis_ty_m": m.getCoordinateSet().get("pelvis_ty").getValue(final),
            "version": osim.GetVersion()}


def interleaved(plants: dict, pelvis_ty: float, rounds: int, plant_chunk_s: float, osim_chunk_s: float,
                hold: tuple[str, ...]) -> dict:
    """Realtime factors measured in alternating chunks (each plant, then OpenSim, `rounds` times), so a
    load change on a shared machine hits both sides alike; ratios of the summed times."""
    osim, m, manager = _opensim_manager(pelvis_ty, 1e-3, hold, 2000.0, 100.0)
    sums = {name: [0.0, 0.0] for name in (*plants, "opensim")}
    t_osim = 0.0
    for _ in range(rounds):
        for name, plant in plants.items():
            r = time_plant(plant, plant_chunk_s)
            sums[name][0] += r["sim_s"]
            sums[name][1] += r["wall_s"]
        t_osim += osim_chunk_s
        t0 = time.perf_counter()
        manager.integrate(t_osim)
        sums["opensim"][0] += osim_chunk_s
        sums["opensim"][1] += time.perf_counter() - t0
    rtf = {name: sim / wall for name, (sim, wall) in sums.items()}
    out = {f"rtf_{name}": round(v, 4 if name == "opensim" else 2) for name, v in rtf.items()}
    out.update({f"ratio_{name}_vs_opensim": round(rtf[name] / rtf["opensim"], 1) for name in plants})
    out["rounds"] = rounds
    return out


def _opensim_manager(pelvis_ty: float, accuracy: float, hold: tuple[str, ...], stiffness: float, damping: float):
    import opensim as osim

    osim.Logger.setLevelString("error")
    if not OSIM_MODEL.exists():
        raise FileNotFoundError(f"{OSIM_MODEL} not found; set AFO_OSIM_DIR to the folder with subject01.osim")
    m = osim.Model(str(OSIM_MODEL))
    m.getCoordinateSet().get("lumbar_extension").set_locked(0, True)
    floor = osim.ContactHalfSpace(osim.Vec3(0, 0, 0), osim.Vec3(0, 0, -np.pi / 2), m.getGround(), "floor")
    m.addContactGeometry(floor)
    p = HuntCrossleyParams()
    hc = osim.HuntCrossleyForce()
    hc.setName("foot_ground")
    hc.setStiffness(p.stiffness)
    hc.setDissipation(p.dissipation)
    hc.setStaticFriction(p.static_friction)
    hc.setDynamicFriction(p.dynamic_friction)
    hc.setViscousFriction(p.viscous_friction)
    hc.setTransitionVelocity(p.transition_velocity)
    hc.addGeometry("floor")
    for fs in FOOT_SPHERES:
        s = SUBJECT01_SEGMENTS[fs.body][0]
        c = [v * s for v in fs.center]
        sphere = osim.ContactSphere(fs.radius * s, osim.Vec3(*c), m.getBodySet().get(fs.body), fs.name)
        m.addContactGeometry(sphere)
        hc.addGeometry(fs.name)
    m.addForce(hc)
    for name in hold:
        spring = osim.SpringGeneralizedForce(name)
        spring.setName(f"hold_{name}")
        spring.setStiffness(stiffness)
        spring.setViscosity(damping)
        spring.setRestLength(0.0)
        m.addForce(spring)
    state = m.initSystem()
    m.getCoordinateSet().get("pelvis_ty").setValue(state, pelvis_ty)
    m.equilibrateMuscles(state)
    manager = osim.Manager(m)
    manager.setIntegratorAccuracy(accuracy)
    state.setTime(0.0)
    manager.initialize(state)
    return osim, m, manager


@contextlib.contextmanager
def balance_solver(mode: str):
    """Which muscle code `BalanceDriver` runs inside the block: "numpy" (its static optimisation and the
    muscle laws in numpy: the code before this work), "laws_c" (as shipped: the muscle laws of
    `hil_sim.cmc_driver` compiled, bitwise the numpy results), "c" (also the static optimisation in C,
    `hil_sim.muscle_solver.torques_to_activations`: what the one-line change in balance_driver.py gives)."""
    import hil_sim.balance_driver as bd
    import hil_sim.cmc_driver as cd
    from hil_sim import muscle_solver

    orig_tta, orig_laws = bd.torques_to_activations, list(cd._C_LAWS)
    cd._muscle_c()                                        # resolve the compiled laws once
    try:
        if mode == "numpy":
            cd._C_LAWS[:] = [None]
        if mode == "c":
            bd.torques_to_activations = muscle_solver.torques_to_activations
        yield
    finally:
        bd.torques_to_activations = orig_tta
        cd._C_LAWS[:] = orig_laws or []


def tracking_plant(variant: ModelVariant, solver: str = "c", path_points: str = DEFAULT_PP) -> MujocoPlant:
    """The full plant driven by the CMC-like `TrackingDriver` (driver (b) of issue 4: MuJoCo inverse
    dynamics of its healthy internal model with contacts, muscles by static optimisation, pelvis
    residuals), every 5 ms; `solver`: its activation solve + muscle laws in "c" (default) or "numpy"."""
    import dataclasses

    import hil_sim.drivers as drivers

    probe = MujocoPlant(variant, path_points=path_points)
    ref = SpringTrackingDriver(probe.model)
    gains = dataclasses.replace(drivers.TrackingGains(), solver=solver)
    tracking = drivers.TrackingDriver(probe.model, ref.reference, gains, ground_offset=ref.ground_offset,
                                      ground_speed=ref.ground_speed,
                                      internal_model=drivers.healthy_internal_model(probe.model))
    return MujocoPlant(variant, driver=tracking, path_points=path_points)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short run (under a minute)")
    ap.add_argument("--balance-residual", type=float, default=0.0,
                    help="pelvis residual scale of the timed driver-(b) BalanceDriver runs (0..1, default 0; "
                         "the unsupported walks always use 0)")
    args = ap.parse_args(argv)
    ours_s, spring_s, osim_s = (1.0, 3.0, 0.5) if args.quick else (5.0, 20.0, 2.0)
    load_before = os.getloadavg()
    variant = ModelVariant.soleus(87.5)
    v5 = ModelVariant.soleus(87.5, timestep=0.005)        # opt-in: 5 ms physics step
    jn = "joints"                                         # the slide-joint path points (the old default)

    # driver (b) first (headline): TrackingDriver with its C solver on the default plant, and before
    full_plant = tracking_plant(variant)
    full = time_plant(full_plant, ours_s)
    full_np_plant = tracking_plant(variant, solver="numpy")
    full_np = time_plant(full_np_plant, ours_s)
    full_j_plant = tracking_plant(variant, path_points=jn)
    full_j = time_plant(full_j_plant, ours_s)

    spring = spring_plant(variant)                       # default: kinematic path points, C loop, dt 2.5 ms
    physics = time_plant(spring, spring_s)
    spring_po = spring_plant(variant, visual=False)      # the same on the physics-only model (bitwise the same)
    physics_po = time_plant(spring_po, spring_s)
    spring_py = spring_plant(variant, python_loop=True)  # the Python step loop (same numbers, old speed)
    physics_py = time_plant(spring_py, spring_s)
    spring_j = spring_plant(variant, path_points=jn)     # slide-joint path points (the old default)
    physics_j = time_plant(spring_j, spring_s)
    spring5 = spring_plant(v5)
    physics5 = time_plant(spring5, spring_s)
    hybrid = hybrid_plant(variant)                       # HIL demo / Stage 2 HIL human (Python driver)
    hyb = time_plant(hybrid, ours_s * 2)
    hybrid_j = hybrid_plant(variant, path_points=jn)
    hyb_j = time_plant(hybrid_j, ours_s * 2)
    standing = MujocoPlant(variant)                      # its state after reset: standing on the feet
    raw = time_raw(standing.model, standing.data.qpos.copy(), 4000 if args.quick else 20000)
    standing_j = MujocoPlant(variant, path_points=jn)
    raw_j = time_raw(standing_j.model, standing_j.data.qpos.copy(), 4000 if args.quick else 20000)
    held = MujocoPlant(variant, driver=PoseHoldDriver(support=HOLD_PELVIS))
    same = time_plant(held, spring_s)
    parts = profile_parts(spring_plant(variant), 2000 if args.quick else 8000)
    eq_s = 3.0 if args.quick else 20.0
    equiv = {   # each: ref = the slide-joint (old default) configuration, alt = the other one
        "dt5ms_joints": compare_walks(spring_plant(variant, path_points=jn), spring_plant(v5, path_points=jn), eq_s),
        "kinematic_path_points": compare_walks(spring_plant(variant, path_points=jn), spring_plant(variant), eq_s),
        "kinematic_path_points_dt5ms": compare_walks(spring_plant(variant, path_points=jn), spring_plant(v5), eq_s),
        "kinematic_path_points_hybrid": compare_walks(hybrid_plant(variant, path_points=jn), hybrid_plant(variant),
                                                      eq_s),
        "joints_path_point_length_error": path_point_length_error(2.0 if args.quick else 8.0),
    }

    pelvis_ty = float(standing.data.qpos[standing.model.joint("pelvis_ty").qposadr[0]])
    from hil_sim.balance_driver import TORQUE_WALKER_GAINS

    # driver (b) BalanceDriver on the healthy plant with the orthosis (actuator off), no pelvis support:
    # by muscles alone on the default (kinematic) plant - as shipped and with the C static optimisation -,
    # the same on the slide-joint plant, ideal torques; then timed runs of the three muscle-code variants
    healthy = ModelVariant()
    walk_s = ours_s if args.quick else 30.0
    with balance_solver("laws_c"):
        unsupported = time_walk(balance_plant(healthy, 0.0), walk_s, assist=False)
        unsupported_joints = time_walk(balance_plant(healthy, 0.0, path_points=jn), walk_s, assist=False)
        torque_walker = time_walk(balance_plant(healthy, 0.0, TORQUE_WALKER_GAINS, "torque"), walk_s, assist=False)
    with balance_solver("c"):
        unsupported_c = time_walk(balance_plant(healthy, 0.0), walk_s, assist=False)
    with balance_solver("laws_c"):
        unsupported_acc = time_walk(balance_plant(healthy, 0.0, accelerate=True), walk_s, assist=False)
        unsupported_comp = time_walk(balance_plant(healthy, 0.0, compiled="exact"), walk_s, assist=False)
        unsupported_fast = time_walk(balance_plant(healthy, 0.0, compiled="fast"), walk_s, assist=False)
        unsupported_5ms = time_walk(balance_plant(healthy, 0.0, compiled="fast", control_dt=0.005), walk_s,
                                    assist=False)
        unsupported_20it = time_walk(balance_plant(healthy, 0.0, FEW_ITERATIONS, compiled="fast"), walk_s,
                                     assist=False)
    timed = {}
    for mode in ("numpy", "laws_c", "c", "accelerated", "compiled", "compiled_fast"):
        comp = {"compiled": "exact", "compiled_fast": "fast"}.get(mode)
        with balance_solver("laws_c" if mode in ("accelerated", "compiled", "compiled_fast") else mode):
            timed[mode] = time_walk(balance_plant(healthy, args.balance_residual, accelerate=mode == "accelerated",
                                                  compiled=comp), ours_s)
    # the headline driver (b): BalanceDriver compiled into the step loop (exact solver: bitwise the Python
    # driver), timed like the other rows (time_plant: actuator firing in 30-60 % of the cycle, no fall stop)
    comp_plant = balance_plant(healthy, 0.0, compiled="exact")
    comp = time_plant(comp_plant, ours_s)
    comp_fast_plant = balance_plant(healthy, 0.0, compiled="fast")
    comp_fast = time_plant(comp_fast_plant, ours_s)
    comp_5ms_plant = balance_plant(healthy, 0.0, compiled="fast", control_dt=0.005)   # opt-in: control every 5 ms
    comp_5ms = time_plant(comp_5ms_plant, ours_s)
    comp_20it_plant = balance_plant(healthy, 0.0, FEW_ITERATIONS, compiled="fast")   # opt-in: 20 FISTA iterations
    comp_20it = time_plant(comp_20it_plant, ours_s)
    # the headline: driver (b)'s speed configuration (fast_balance_driver) on the physics-only model, and
    # the same on the full model (what the physics-only model saves)
    speed_pl = speed_plant(healthy)
    speed = time_plant(speed_pl, ours_s)
    speed_full_pl = speed_plant(healthy, visual=True)
    speed_full = time_plant(speed_full_pl, ours_s)
    with balance_solver("laws_c"):
        unsup_speed_pl = speed_plant(healthy)
        unsupported_speed = time_walk(unsup_speed_pl, walk_s, assist=False)
    st = getattr(unsup_speed_pl.driver, "solver_stats", None)
    calls = max(1.0, unsupported_speed["sim_s"] / unsup_speed_pl.driver.control_dt)
    speed_solver = None if st is None else {**st, "iterations_per_call": round(st["iterations_total"] / calls, 2),
                                            "exact_lambda_per_call": round(st["exact_lambdas"] / calls, 3)}

    try:
        osim_res = opensim_forward(osim_s, pelvis_ty=pelvis_ty, hold=PoseHoldDriver.JOINTS + HOLD_PELVIS)
    except Exception as exc:   # noqa: BLE001 - report why OpenSim could not run, keep our numbers
        osim_res = {"rtf": None, "error": f"{type(exc).__name__}: {exc}"}
    inter = None
    if osim_res["rtf"] is not None:
        plants = {"speed_config": speed_pl, "speed_config_full_model": speed_full_pl,
                  "balance_compiled": comp_plant, "balance_compiled_fast": comp_fast_plant,
                  "balance_compiled_fast_5ms": comp_5ms_plant, "balance_compiled_fast_20it": comp_20it_plant,
                  "full": full_plant, "full_numpy": full_np_plant, "physics": spring,
                  "physics_physics_only_model": spring_po,
                  "physics_python_loop": spring_py, "physics_joints": spring_j, "dt5ms": spring5,
                  "hybrid": hybrid, "hybrid_joints": hybrid_j, "standing": held}
        for p in plants.values():
            p.reset()
        inter = interleaved(plants, pelvis_ty=pelvis_ty, rounds=3 if args.quick else 8, plant_chunk_s=1.0,
                            osim_chunk_s=0.1, hold=PoseHoldDriver.JOINTS + HOLD_PELVIS)

    def ratio(r):
        return None if osim_res["rtf"] is None else round(r["rtf"] / osim_res["rtf"], 1)

    def cpu(r):
        return None if r["rtf_cpu"] is None else round(r["rtf_cpu"], 2)

    def brief(r):
        keep = ("seconds_walked", "fallen", "us_per_step", "rtf", "joint_rmse_deg", "grf_vertical_corr",
                "grf_peak_bw", "max_reserve", "max_residual", "strikes")
        return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items() if k in keep}

    result = {
        "bench": "physics",
        "quick": args.quick,
        "dt_s": full_plant.dt,
        "path_points_default": DEFAULT_PP,
        "driver_b": "hil_sim.balance_driver.BalanceDriver compiled into the step loop; realtime_factor: its speed "
                    "configuration (realtime_factor_config); realtime_factor_exact: exact solver every 2.5 ms "
                    "(bitwise the Python driver; the headline before 22 Dec round 3); TrackingDriver rows: "
                    "realtime_factor_tracking*",
        "realtime_factor": round(speed["rtf"], 3),
        "realtime_factor_cpu": cpu(speed),
        "realtime_factor_config": SPEED_CONFIG,
        "us_per_step": round(speed["us_per_step"], 1),
        "realtime_factor_speed_config_full_model": round(speed_full["rtf"], 3),
        "realtime_factor_speed_config_full_model_cpu": cpu(speed_full),
        "realtime_factor_exact": round(comp["rtf"], 3),
        "realtime_factor_exact_cpu": cpu(comp),
        "us_per_step_exact": round(comp["us_per_step"], 1),
        "realtime_factor_fast": round(comp_fast["rtf"], 3),
        "realtime_factor_fast_cpu": cpu(comp_fast),
        "us_per_step_fast": round(comp_fast["us_per_step"], 1),
        "realtime_factor_fast_control_5ms": round(comp_5ms["rtf"], 3),
        "realtime_factor_fast_control_5ms_cpu": cpu(comp_5ms),
        "realtime_factor_fast_20_iterations": round(comp_20it["rtf"], 3),
        "realtime_factor_fast_20_iterations_cpu": cpu(comp_20it),
        "realtime_factor_tracking": round(full["rtf"], 3),
        "realtime_factor_tracking_cpu": cpu(full),
        "us_per_step_tracking": round(full["us_per_step"], 1),
        "rows": {
            "speed_config": {"driver": "fast_balance_driver: BalanceDriver in the C step loop, control every 5 ms, "
                             "solver='adaptive' (the headline)", "dt_ms": 2.5, "path_points": DEFAULT_PP,
                             "loop": speed_pl.step_backend, "model": "healthy + orthosis, physics-only (visual=False)"},
            "speed_config_full_model": {"driver": "fast_balance_driver", "dt_ms": 2.5, "path_points": DEFAULT_PP,
                                        "loop": speed_full_pl.step_backend,
                                        "model": "healthy + orthosis, full model (visual=True)"},
            "physics_physics_only_model": {"driver": "SpringTrackingDriver", "dt_ms": 2.5, "path_points": DEFAULT_PP,
                                           "loop": spring_po.step_backend, "model": "physics-only (visual=False)"},
            "balance_compiled": {"driver": "BalanceDriver in the C step loop (driver (b), every 2.5 ms, exact solver)",
                                 "dt_ms": 2.5, "path_points": DEFAULT_PP, "loop": comp_plant.step_backend,
                                 "model": "healthy + orthosis (actuator pattern on)"},
            "balance_compiled_fast": {"driver": "BalanceDriver in the C step loop, solver='fast'", "dt_ms": 2.5,
                                      "path_points": DEFAULT_PP, "loop": comp_fast_plant.step_backend,
                                      "model": "healthy + orthosis (actuator pattern on)"},
            "balance_compiled_fast_5ms": {"driver": "BalanceDriver in the C step loop, solver='fast', control_dt 5 ms "
                                          "(opt-in)", "dt_ms": 2.5, "path_points": DEFAULT_PP,
                                          "loop": comp_5ms_plant.step_backend,
                                          "model": "healthy + orthosis (actuator pattern on)"},
            "balance_compiled_fast_20it": {"driver": "BalanceDriver in the C step loop, solver='fast', 20 FISTA "
                                           "iterations (opt-in BalanceGains(iterations=20))", "dt_ms": 2.5,
                                           "path_points": DEFAULT_PP, "loop": comp_20it_plant.step_backend,
                                           "model": "healthy + orthosis (actuator pattern on)"},
            "full": {"driver": "hil_sim.drivers.TrackingDriver (driver (b), every 5 ms, C solver)", "dt_ms": 2.5,
                     "path_points": DEFAULT_PP, "loop": full_plant.step_backend},
            "full_numpy": {"driver": "TrackingDriver, solver='numpy' (before)", "dt_ms": 2.5,
                           "path_points": DEFAULT_PP, "loop": full_np_plant.step_backend},
            "full_joints": {"driver": "TrackingDriver, C solver", "dt_ms": 2.5, "path_points": jn,
                            "loop": full_j_plant.step_backend},
            "physics": {"driver": "SpringTrackingDriver", "dt_ms": 2.5, "path_points": DEFAULT_PP,
                        "loop": spring.step_backend},
            "physics_python_loop": {"driver": "SpringTrackingDriver", "dt_ms": 2.5, "path_points": DEFAULT_PP,
                                    "loop": "python"},
            "physics_joints": {"driver": "SpringTrackingDriver", "dt_ms": 2.5, "path_points": jn,
                               "loop": spring_j.step_backend},
            "dt5ms": {"driver": "SpringTrackingDriver", "dt_ms": 5.0, "path_points": DEFAULT_PP,
                      "loop": spring5.step_backend, "opt_in": "ModelVariant(timestep=0.005)"},
            "hybrid": {"driver": "hil_sim.hybrid_driver.AnkleMuscleDriver (every step)", "dt_ms": 2.5,
                       "path_points": DEFAULT_PP, "loop": hybrid.step_backend},
            "hybrid_joints": {"driver": "AnkleMuscleDriver (every step)", "dt_ms": 2.5, "path_points": jn,
                              "loop": hybrid_j.step_backend},
        },
        "realtime_factor_full_numpy": round(full_np["rtf"], 3),
        "realtime_factor_full_joints": round(full_j["rtf"], 3),
        "realtime_factor_physics": round(physics["rtf"], 2),
        "us_per_step_physics": round(physics["us_per_step"], 1),
        "realtime_factor_physics_python_loop": round(physics_py["rtf"], 2),
        "us_per_step_physics_python_loop": round(physics_py["us_per_step"], 1),
        "realtime_factor_physics_joints": round(physics_j["rtf"], 2),
        "us_per_step_physics_joints": round(physics_j["us_per_step"], 1),
        "realtime_factor_physics_dt5ms": round(physics5["rtf"], 2),
        "us_per_step_physics_dt5ms": round(physics5["us_per_step"], 1),
        "realtime_factor_hybrid": round(hyb["rtf"], 2),
        "us_per_step_hybrid": round(hyb["us_per_step"], 1),
        "realtime_factor_hybrid_joints": round(hyb_j["rtf"], 2),
        "us_per_step_hybrid_joints": round(hyb_j["us_per_step"], 1),
        "realtime_factor_standing": round(same["rtf"], 2),
        "us_per_step_standing": round(same["us_per_step"], 1),
        "realtime_factor_raw_mujoco": round(raw["rtf"], 1),
        "us_per_step_raw_mujoco": round(raw["us_per_step"], 1),
        "realtime_factor_raw_mujoco_joints": round(raw_j["rtf"], 1),
        "us_per_step_raw_mujoco_joints": round(raw_j["us_per_step"], 1),
        "realtime_factor_physics_only_model": round(physics_po["rtf"], 2),
        "us_per_step_physics_only_model": round(physics_po["us_per_step"], 1),
        "realtime_factor_per_cpu_s": {k: cpu(r) for k, r in (
            ("speed_config", speed), ("speed_config_full_model", speed_full),
            ("physics_physics_only_model", physics_po), ("balance_compiled", comp), ("balance_compiled_fast", comp_fast),
            ("balance_compiled_fast_5ms", comp_5ms), ("balance_compiled_fast_20it", comp_20it), ("full", full), ("full_numpy", full_np), ("full_joints", full_j), ("physics", physics),
            ("physics_python_loop", physics_py), ("physics_joints", physics_j), ("dt5ms", physics5),
            ("hybrid", hyb), ("hybrid_joints", hyb_j), ("standing", same))},
        "opensim_realtime_factor": None if osim_res["rtf"] is None else round(osim_res["rtf"], 4),
        "opensim": osim_res,
        "ratio_driver_b_vs_opensim": ratio(speed),
        "ratio_driver_b_exact_vs_opensim": ratio(comp),
        "ratio_driver_b_fast_vs_opensim": ratio(comp_fast),
        "ratio_driver_b_fast_5ms_vs_opensim": ratio(comp_5ms),
        "ratio_driver_b_fast_20it_vs_opensim": ratio(comp_20it),
        "ratio_full_vs_opensim": ratio(full),
        "ratio_physics_vs_opensim": ratio(physics),
        "ratio_physics_joints_vs_opensim": ratio(physics_j),
        "ratio_standing_vs_opensim": ratio(same),
        "interleaved": inter,
        "balance_driver": {
            "unsupported": brief(unsupported), "unsupported_c_solver": brief(unsupported_c),
            "unsupported_accelerated": brief(unsupported_acc), "unsupported_compiled": brief(unsupported_comp),
            "unsupported_speed_configuration": {**brief(unsupported_speed), "solver": speed_solver},
            "unsupported_compiled_fast": brief(unsupported_fast),
            "unsupported_compiled_fast_control_5ms": brief(unsupported_5ms),
            "unsupported_compiled_fast_20_iterations": brief(unsupported_20it),
            "unsupported_joints_plant": brief(unsupported_joints), "torque_walker": brief(torque_walker),
            "timed": {k: {"sim_s": r["sim_s"], "us_per_step": round(r["us_per_step"], 1),
                          "rtf": None if r["rtf"] is None else round(r["rtf"], 3),
                          "rtf_cpu": None if r["rtf_cpu"] is None else round(r["rtf_cpu"], 3), "fallen": r["fallen"]}
                      for k, r in timed.items()},
            "realtime_factor": None if timed["laws_c"]["rtf"] is None else round(timed["laws_c"]["rtf"], 3),
            "realtime_factor_c_solver": None if timed["c"]["rtf"] is None else round(timed["c"]["rtf"], 3),
            "realtime_factor_numpy": None if timed["numpy"]["rtf"] is None else round(timed["numpy"]["rtf"], 3),
            "realtime_factor_accelerated": None if timed["accelerated"]["rtf"] is None
            else round(timed["accelerated"]["rtf"], 3),
            "realtime_factor_compiled": None if timed["compiled"]["rtf"] is None else round(timed["compiled"]["rtf"], 3),
            "realtime_factor_compiled_fast": None if timed["compiled_fast"]["rtf"] is None
            else round(timed["compiled_fast"]["rtf"], 3)},
        "profile_us_per_step": parts,
        "equivalence": equiv,
        "sim_seconds": {"driver_b": comp["sim_s"], "full": full["sim_s"], "physics": physics["sim_s"], "hybrid": hyb["sim_s"],
                        "standing": same["sim_s"], "opensim": osim_s},
        "efm_backend": getattr(full_plant, "_efm", None) and full_plant._efm.backend,
        "contact_backend": getattr(full_plant, "contact_backend", "python"),
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "fallen": {"speed_config": speed["fallen"], "speed_config_full_model": speed_full["fallen"],
                   "balance_compiled": comp["fallen"], "balance_compiled_fast": comp_fast["fallen"], "full": full["fallen"], "full_numpy": full_np["fallen"], "physics": physics["fallen"],
                   "physics_joints": physics_j["fallen"], "physics_dt5ms": physics5["fallen"],
                   "hybrid": hyb["fallen"], "hybrid_joints": hyb_j["fallen"]},
        "load_average_1min": [round(load_before[0], 2), round(os.getloadavg()[0], 2)],
        "machine": f"{platform.machine()} {os.cpu_count()} cpu, python {platform.python_version()}, mujoco {mujoco.__version__}",
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
