"""Physics speed: our MuJoCo plant beside OpenSim 4.6 forward dynamics of gait10dof18musc, in one run.

    python -m bench.physics [--quick]

Ours (single thread, one process), all on the same model (scaled 9-DOF human + orthosis, soleus -87.5 %):
  * `realtime_factor`: the full plant - MuJoCo + Hunt-Crossley feet + EFM cuff + pneumatic actuator -
    driven by the CMC-like tracking controller `hil_sim.drivers.TrackingDriver` (driver (b)).
  * `realtime_factor_physics`: the same plant with the cheap `SpringTrackingDriver` (the physics alone);
    `realtime_factor_physics_dt5ms`: the same at a 5 ms physics step (stable since the Hunt-Crossley
    dissipation and friction are integrated implicitly).
  * `realtime_factor_standing`: the same plant standing, joints held by springs (`PoseHoldDriver`),
    muscles passive - the scenario OpenSim runs, so `ratio_standing_vs_opensim` is like for like.
  * `realtime_factor_raw_mujoco`: bare `mj_step` on the same compiled model (no Python forces).
OpenSim (`opensim_realtime_factor`): `subject01.osim` (lumbar locked: 9 DOF, 18 Millard muscles,
passive), the same three spheres per foot and Table I `HuntCrossleyForce`, hip/knee/ankle and pelvis
tx/tilt held by `SpringGeneralizedForce`s like ours, `osim.Manager` (RK-Merson, accuracy 1e-3).
`interleaved`: the spring walk, the standing plant and OpenSim timed again in alternating chunks
(1 s of ours each, 0.1 s of OpenSim, 8 rounds), so that a load change on a shared machine hits both
sides alike: its ratios are the ones to quote on a loaded machine.
Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import mujoco
import numpy as np

from hil_sim.contact import HuntCrossleyParams
from hil_sim.model import FOOT_SPHERES, SUBJECT01_SEGMENTS, ModelVariant
from hil_sim.physics_plant import MujocoPlant, PoseHoldDriver, SpringTrackingDriver

HOLD_PELVIS = ("pelvis_tx", "pelvis_tilt")     # held upright; the vertical is left to the feet
OSIM_MODEL = Path(os.environ.get("AFO_OSIM_DIR", Path(__file__).resolve().parents[1] / "hil_sim" / "assets" / "gait10dof18musc" / "osim")) / "subject01.osim"


def _assist_pattern(plant: MujocoPlant) -> None:
    plant.set_actuator_command(1.0 if 0.3 < plant.truth().gait_phase < 0.6 else 0.0)


def time_plant(plant: MujocoPlant, sim_seconds: float, chunk_s: float = 0.05) -> dict:
    """Wall time of `sim_seconds` of simulation, actuator on in 30-60 % of the cycle."""
    n_chunk = max(1, int(round(chunk_s / plant.dt)))
    n = max(1, int(round(sim_seconds / (n_chunk * plant.dt))))
    t0 = time.perf_counter()
    for _ in range(n):
        _assist_pattern(plant)
        plant.step(n_chunk)
    wall = time.perf_counter() - t0
    sim = n * n_chunk * plant.dt
    return {"sim_s": sim, "wall_s": wall, "us_per_step": wall / (n * n_chunk) * 1e6, "rtf": sim / wall,
            "fallen": plant.fallen}


def time_raw(model: mujoco.MjModel, qpos: np.ndarray, steps: int) -> dict:
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_forward(model, d)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, d)
    wall = time.perf_counter() - t0
    return {"us_per_step": wall / steps * 1e6, "rtf": steps * model.opt.timestep / wall}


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short run (under a minute)")
    args = ap.parse_args(argv)
    ours_s, spring_s, osim_s = (1.0, 3.0, 0.5) if args.quick else (5.0, 20.0, 2.0)
    variant = ModelVariant.soleus(87.5)

    spring = MujocoPlant(variant)
    spring = MujocoPlant(variant, driver=SpringTrackingDriver(spring.model, vertical_support=5000.0))
    physics = time_plant(spring, spring_s)
    v5 = ModelVariant.soleus(87.5, timestep=0.005)        # the same spring walk at a 5 ms physics step
    spring5 = MujocoPlant(v5)
    spring5 = MujocoPlant(v5, driver=SpringTrackingDriver(spring5.model, vertical_support=5000.0))
    physics5 = time_plant(spring5, spring_s)
    standing = MujocoPlant(variant)                      # its state after reset: standing on the feet
    raw = time_raw(standing.model, standing.data.qpos.copy(), 4000 if args.quick else 20000)
    held = MujocoPlant(variant, driver=PoseHoldDriver(support=HOLD_PELVIS))
    same = time_plant(held, spring_s)

    import hil_sim.drivers as drivers

    probe = MujocoPlant(variant)
    ref = SpringTrackingDriver(probe.model)
    extra = {}
    if hasattr(drivers, "healthy_internal_model"):      # the driver's contact-aware internal model
        extra["internal_model"] = drivers.healthy_internal_model(probe.model)
    tracking = drivers.TrackingDriver(probe.model, ref.reference, ground_offset=ref.ground_offset,
                                      ground_speed=ref.ground_speed, **extra)
    full_plant = MujocoPlant(variant, driver=tracking)
    full = time_plant(full_plant, ours_s)

    try:
        osim_res = opensim_forward(osim_s, pelvis_ty=float(probe.data.qpos[probe.model.joint("pelvis_ty").qposadr[0]]),
                                   hold=PoseHoldDriver.JOINTS + HOLD_PELVIS)
    except Exception as exc:   # noqa: BLE001 - report why OpenSim could not run, keep our numbers
        osim_res = {"rtf": None, "error": f"{type(exc).__name__}: {exc}"}
    inter = None
    if osim_res["rtf"] is not None:
        spring.reset()
        held.reset()
        inter = interleaved({"physics": spring, "standing": held},
                            pelvis_ty=float(probe.data.qpos[probe.model.joint("pelvis_ty").qposadr[0]]),
                            rounds=3 if args.quick else 8, plant_chunk_s=1.0, osim_chunk_s=0.1,
                            hold=PoseHoldDriver.JOINTS + HOLD_PELVIS)

    result = {
        "bench": "physics",
        "quick": args.quick,
        "dt_s": full_plant.dt,
        "realtime_factor": round(full["rtf"], 3),
        "us_per_step": round(full["us_per_step"], 1),
        "realtime_factor_physics": round(physics["rtf"], 2),
        "us_per_step_physics": round(physics["us_per_step"], 1),
        "realtime_factor_physics_dt5ms": round(physics5["rtf"], 2),
        "us_per_step_physics_dt5ms": round(physics5["us_per_step"], 1),
        "realtime_factor_standing": round(same["rtf"], 2),
        "us_per_step_standing": round(same["us_per_step"], 1),
        "realtime_factor_raw_mujoco": round(raw["rtf"], 1),
        "us_per_step_raw_mujoco": round(raw["us_per_step"], 1),
        "opensim_realtime_factor": None if osim_res["rtf"] is None else round(osim_res["rtf"], 4),
        "opensim": osim_res,
        "ratio_full_vs_opensim": None if osim_res["rtf"] is None else round(full["rtf"] / osim_res["rtf"], 1),
        "ratio_physics_vs_opensim": None if osim_res["rtf"] is None else round(physics["rtf"] / osim_res["rtf"], 1),
        "ratio_standing_vs_opensim": None if osim_res["rtf"] is None else round(same["rtf"] / osim_res["rtf"], 1),
        "interleaved": inter,
        "sim_seconds": {"full": full["sim_s"], "physics": physics["sim_s"], "standing": same["sim_s"],
                        "opensim": osim_s},
        "efm_backend": getattr(full_plant, "_efm", None) and full_plant._efm.backend,
        "contact_backend": getattr(full_plant, "contact_backend", "python"),
        "fallen": {"full": full["fallen"], "physics": physics["fallen"], "physics_dt5ms": physics5["fallen"]},
        "machine": f"{platform.machine()} {os.cpu_count()} cpu, python {platform.python_version()}, mujoco {mujoco.__version__}",
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
