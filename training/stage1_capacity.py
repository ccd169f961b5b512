"""Stage 1 diagnosis: can the 18 muscles produce the reference gait's joint moments at the reference state?

Along one reference gait cycle (`--samples` phases) the HIL plant's model (the Stage 1 env's: kinematic path
points, orthosis attached, healthy) is put in the reference state (q, qd at that time, on the env's floor, as
`PlantStage1Env.reset` does) and compared:

* required joint moments (N*m, model coordinates: hip flexion +, knee extension +, ankle dorsiflexion +):
  (a) `id`: the reference pipeline's inverse dynamics (`subject01_walk_ID.sto`, OpenSim ID with the measured
  GRF on subject01, the model this one is scaled to), mass-scaled to the model as `BalanceDriver` does;
  (b) `mj`: `mujoco.mj_inverse` on this model at the reference q, qd, qdd with the measured GRF applied at its
  measured centre of pressure (lab x -> world x at the reference pelvis_tx; the residual pelvis wrench says
  how consistent the two are);
* the muscles' capacity at that state: per joint, the passive moment plus the sum of the positive (max) or
  negative (min) moments per unit activation (moment arm x max isometric force x force-length x
  force-velocity, MuJoCo's muscle law: what `BalanceDriver._muscle_matrix` uses); and jointly: the 6 leg
  moments solved at once by bounded least squares over 18 activations in [0, 1] (bi-articular muscles shared),
  whose residual (`unmet`) is what no activation pattern gives.

Prints per joint the phases where the requirement leaves the capacity, the knee extensors' state at the
stance phases, and writes a JSON report (`--out`). `python -m training.stage1_capacity --out
training/reports/stage1/capacity.json`. Units: N*m, rad, m, N.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import mujoco
import numpy as np

from hil_sim.drivers import LEG_DOFS
from hil_sim.reference import MOMENTS, MUSCLES

_LEGS = tuple(LEG_DOFS)


def _env(config: str):
    from training.config import load_config
    from training.envs_plant import PlantStage1Env

    return PlantStage1Env(load_config(config).env)


def set_reference_state(env, t: float) -> None:
    """The env's model in the reference state at time t (q, qd on the env's floor; path points moved)."""
    p, d, m = env.plant, env.data, env.model
    p.reset()
    q, qd = env.reference_state(t)
    env.coords.set_state(d, q, qd)
    if p.has_orthosis:
        d.qpos[p._orth_q] = d.qpos[p._ankle_q]
        d.qvel[p._orth_v] = d.qvel[p._ankle_v]
    if p._pp is not None:
        p._pp.pre(m, d)
    mujoco.mj_forward(m, d)
    if p._pp is not None:
        p._pp.post(m, d)


def mj_inverse_moments(env, t: float, grf_file_rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(6 leg moments N*m in LEG_DOFS order, 3 pelvis residuals N, N, N*m) from mj_inverse at the reference
    state and acceleration at t with the measured GRF (`grf_file_rows`: fx, fy, px per foot) applied."""
    m, d, c = env.model, env.data, env.coords
    ref = env.ref
    qdd = ref.qdd(t)[c.ref_index]
    set_reference_state(env, t)                     # mj_forward overwrites qacc: set it afterwards
    d.qacc[:] = 0.0
    d.qacc[c.dadr] = qdd
    c.coupled_accelerations(d)
    if env.plant.has_orthosis:
        d.qacc[env.plant._orth_v] = d.qacc[env.plant._ankle_v]
    d.xfrc_applied[:] = 0.0
    d.qfrc_applied[:] = 0.0
    tx_lab = float(ref.q(t)[ref.index("pelvis_tx")])
    tx_world = float(d.qpos[c.qadr[c.index("pelvis_tx")]])
    for side, body in enumerate(("calcn_r", "calcn_l")):
        fx, fy, px = grf_file_rows[side]
        if fy <= 1.0:
            continue
        b = m.body(body).id
        point = np.array([px - tx_lab + tx_world, 0.0, 0.0])      # floor height: the lowest foot sphere
        point[2] = 0.0
        f = np.array([fx, 0.0, fy])
        arm = point - d.xipos[b]
        d.xfrc_applied[b, :3] = f
        d.xfrc_applied[b, 3:] = np.cross(arm, f)
    # xfrc_applied acts at the body's COM (xipos): force + the moment of the force about it
    mujoco.mj_inverse(m, d)
    ext = np.zeros(m.nv)
    for b in (m.body("calcn_r").id, m.body("calcn_l").id):
        if np.any(d.xfrc_applied[b]):
            jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jacBodyCom(m, d, jp, jr, b)
            ext += jp.T @ d.xfrc_applied[b, :3] + jr.T @ d.xfrc_applied[b, 3:]
    tau = d.qfrc_inverse - ext                      # generalized force the joints must supply
    jac = c.jacobian(d)                             # (nv, n_ind): project onto the independent coordinates
    tau_ind = jac.T @ tau
    legs = np.array([c.index(n) for n in _LEGS])
    pel = np.array([c.index(n) for n in ("pelvis_tx", "pelvis_ty", "pelvis_tilt")])
    d.xfrc_applied[:] = 0.0
    return tau_ind[legs], tau_ind[pel]


def _cop_rows(ref) -> callable:
    from hil_sim.reference import read_storage

    g = read_storage(Path(ref_dir()) / "subject01_walk_grf.mot")
    cols = [g.column(n) for n in ("ground_force_vx", "ground_force_vy", "ground_force_px",
                                  "1_ground_force_vx", "1_ground_force_vy", "1_ground_force_px")]
    tt = g.time - ref.t_start

    def rows(t: float) -> np.ndarray:
        x = float(np.mod(t, ref.period))
        v = [np.interp(x, tt, col) for col in cols]
        return np.array([v[:3], v[3:]])
    return rows


def ref_dir() -> str:
    from hil_sim.reference import DEFAULT_REFERENCE_DIR

    return str(DEFAULT_REFERENCE_DIR)


def capacity(env, driver, t: float) -> dict:
    """Muscle capacity at the reference state at t: per-joint max/min (N*m), the joint solution's
    unmet moments against the `id` requirement, and the knee extensors' normalised fibre length / FL gain."""
    from hil_sim.balance_driver import torques_to_activations

    set_reference_state(env, t)
    tpa, passive = driver._muscle_matrix(env.model, env.data)
    hi = passive + np.clip(tpa, 0.0, None).sum(axis=1)
    lo = passive + np.clip(tpa, None, 0.0).sum(axis=1)
    req = driver._lookup(driver._mom, t) / 1.0
    a, _r = torques_to_activations(req, tpa, passive, np.zeros(18), np.ones(18), effort_weight=1e-8,
                                   reserve_limit=0.0, x0=np.concatenate([np.full(18, 0.1), np.zeros(6)]),
                                   iterations=2000)
    unmet = req - (tpa @ a + passive)
    return {"max": hi, "min": lo, "passive": passive, "required_id": req, "unmet_joint": unmet,
            "activation": a, "tpa": tpa}


def muscle_state(env, driver) -> dict[str, np.ndarray]:
    """Normalised fibre length (MuJoCo's L / L0 mapped to [range0, range1]) and normalised velocity per muscle
    at the current state, plus the FLV gain as a fraction of the max isometric force."""
    d = env.data
    ids = driver.muscle_ids
    prm, lr, acc0 = driver._prm, driver._lr, driver._acc0
    force = prm[:, 2].copy()
    neg = force < 0
    force[neg] = prm[neg, 3] / np.maximum(1e-15, acc0[neg])
    l0 = (lr[:, 1] - lr[:, 0]) / (prm[:, 1] - prm[:, 0])
    ln = prm[:, 0] + (d.actuator_length[ids] - lr[:, 0]) / l0
    from hil_sim.cmc_driver import muscle_gain

    g = -muscle_gain(d.actuator_length[ids], d.actuator_velocity[ids], lr, acc0, prm)
    return {"fmax_n": force, "l_norm": ln, "flv": g / force, "range": prm[:, :2], "lmin_lmax": prm[:, 4:6],
            "l0_m": l0}


def run(config: str, samples: int, out: str | None) -> dict:
    from hil_sim.balance_driver import BalanceDriver

    env = _env(config)
    drv = BalanceDriver(env.model, env.ref, control_dt=env.cfg.control_dt, foot_sink_m=env.cfg.foot_sink_m)
    ref = env.ref
    cop = _cop_rows(ref)
    ts = np.arange(samples) * ref.period / samples
    rows = []
    for t in ts:
        cap = capacity(env, drv, float(t))
        ms = muscle_state(env, drv)
        z = env.data.geom_xpos[env.plant._sphere_geoms, 2] - env.plant._sphere_radii     # sphere bottoms, m
        clearance = [float(z[:3].min()), float(z[3:].min())]
        heel = [float(z[0]), float(z[3])]
        mj_legs, mj_pel = mj_inverse_moments(env, float(t), cop(float(t)))
        rows.append({"t": float(t), "phase": float(t / ref.period), **{k: np.asarray(v).tolist() for k, v in cap.items()
                                                                      if k != "tpa"},
                     "required_mj": mj_legs.tolist(), "pelvis_residual_mj": mj_pel.tolist(),
                     "foot_clearance_m": clearance, "heel_height_m": heel,
                     "grf_vertical_n": [float(g[1]) for g in ref.grf(float(t))],
                     "l_norm": ms["l_norm"].tolist(), "flv": ms["flv"].tolist(),
                     "q_knee": [float(env.q()[env.coords.index(k)]) for k in ("knee_angle_r", "knee_angle_l")]})
    ms = muscle_state(env, drv)
    summary = {"joints": list(_LEGS), "muscles": list(MUSCLES), "fmax_n": ms["fmax_n"].tolist(),
               "fibre_range": ms["range"].tolist(), "fl_lmin_lmax": ms["lmin_lmax"].tolist(),
               "l0_m": ms["l0_m"].tolist(), "mass_scale": drv._mass_scale,
               "model_mass_kg": float(env.model.body_subtreemass[0]),
               "reference_body_weight_n": float(ref.body_weight_n), "per_joint": {}}
    for j, name in enumerate(_LEGS):
        for key in ("required_id", "required_mj"):
            r = np.array([row[key][j] for row in rows])
            hi = np.array([row["max"][j] for row in rows])
            lo = np.array([row["min"][j] for row in rows])
            over = (r > hi) | (r < lo)
            summary["per_joint"].setdefault(name, {})[key] = {
                "peak_pos": float(r.max()), "peak_neg": float(r.min()),
                "phases_over_capacity": [round(rows[i]["phase"], 3) for i in np.flatnonzero(over)],
                "max_excess": float(np.max(np.maximum(r - hi, lo - r))),
            }
        un = np.array([row["unmet_joint"][j] for row in rows])
        summary["per_joint"][name]["unmet_joint_solution"] = {
            "rms": float(np.sqrt(np.mean(un ** 2))), "max_abs": float(np.max(np.abs(un))),
            "phases_over_5nm": [round(rows[i]["phase"], 3) for i in np.flatnonzero(np.abs(un) > 5.0)]}
        util = []
        for row in rows:            # share of the muscles' range beyond passive the requirement takes
            req, hi, lo, pas = row["required_id"][j], row["max"][j], row["min"][j], row["passive"][j]
            util.append((req - pas) / (hi - pas) if req > pas else (req - pas) / (lo - pas) if req < pas else 0.0)
        k = int(np.argmax(util))
        summary["per_joint"][name]["max_utilisation"] = {"share": float(util[k]), "phase": rows[k]["phase"]}
        summary["per_joint"][name]["capacity_range"] = [float(min(r["min"][j] for r in rows)),
                                                         float(max(r["max"][j] for r in rows))]
    # where the reference, put on this model's floor, has each foot touch down vs its measured heel strike
    summary["touchdown"] = {}
    for side, name in enumerate(("right", "left")):
        load = np.array([r["grf_vertical_n"][side] for r in rows])
        clr = np.array([r["foot_clearance_m"][side] for r in rows])
        n = len(rows)
        strike = next(k for k in range(n) if load[k] > 20.0 and load[k - 1] <= 20.0)
        touch = next((strike + k) % n for k in range(n) if clr[(strike + k) % n] <= 0.0)
        summary["touchdown"][name] = {"measured_heel_strike_phase": rows[strike]["phase"],
                                      "model_touchdown_phase": rows[touch]["phase"],
                                      "heel_height_at_strike_m": rows[strike]["heel_height_m"][side],
                                      "min_swing_clearance_m": float(clr[load < 20.0].min())}
    rows = [{k: (np.round(v, 3).tolist() if isinstance(v, list) else round(v, 4)) for k, v in r.items()} for r in rows]
    rep = {"config": config, "samples": samples, "summary": summary, "rows": rows,
           "moments_order": list(MOMENTS)}
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(rep, indent=1))
    return rep


def _print(rep: dict) -> None:
    s = rep["summary"]
    print(f"model mass {s['model_mass_kg']:.2f} kg, reference BW {s['reference_body_weight_n']:.1f} N, "
          f"ID mass scale {s['mass_scale']:.3f}")
    print("right leg: muscle Fmax(N) L0(m) range lmin lmax")
    for k in range(9):
        print(f"  {s['muscles'][k]:13s} {s['fmax_n'][k]:6.0f} {s['l0_m'][k]:.3f} {s['fibre_range'][k]} "
              f"{s['fl_lmin_lmax'][k]}")
    for name, v in s["per_joint"].items():
        print(f"{name}: capacity {v['capacity_range'][0]:.0f}..{v['capacity_range'][1]:.0f} N*m; "
              f"ID {v['required_id']['peak_neg']:.0f}..{v['required_id']['peak_pos']:.0f} over at "
              f"{v['required_id']['phases_over_capacity']} (excess {v['required_id']['max_excess']:.0f}); "
              f"mj {v['required_mj']['peak_neg']:.0f}..{v['required_mj']['peak_pos']:.0f} over at "
              f"{v['required_mj']['phases_over_capacity']}; joint-solution unmet rms "
              f"{v['unmet_joint_solution']['rms']:.1f} max {v['unmet_joint_solution']['max_abs']:.1f} "
              f"at {v['unmet_joint_solution']['phases_over_5nm']}; max utilisation "
              f"{v['max_utilisation']['share']:.2f} at phase {v['max_utilisation']['phase']:.2f}")
    for name, v in s["touchdown"].items():
        print(f"{name} foot on this floor: measured heel strike at phase {v['measured_heel_strike_phase']:.2f}, "
              f"heel {100 * v['heel_height_at_strike_m']:.1f} cm above the floor then; the model's foot touches at "
              f"{v['model_touchdown_phase']:.2f}; min swing clearance {100 * v['min_swing_clearance_m']:.1f} cm")
    print("phase  knee_r(deg)  ID knee_r  max/min knee_r  unmet_r | vasti_r ln flv | rect_fem_r ln flv | pelvis res mj")
    iv, ir = s["muscles"].index("vasti_r"), s["muscles"].index("rect_fem_r")
    for row in rep["rows"][::max(1, len(rep["rows"]) // 25)]:
        print(f"{row['phase']:.2f}  {np.degrees(row['q_knee'][0]):7.1f}  {row['required_id'][1]:8.1f}  "
              f"{row['max'][1]:7.1f}/{row['min'][1]:7.1f}  {row['unmet_joint'][1]:6.1f} | "
              f"{row['l_norm'][iv]:.2f} {row['flv'][iv]:.2f} | {row['l_norm'][ir]:.2f} {row['flv'][ir]:.2f} | "
              + " ".join(f"{x:.0f}" for x in row["pelvis_residual_mj"]))


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.stage1_capacity", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="training/configs/stage1_bc_balance.yaml")
    ap.add_argument("--samples", type=int, default=100)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    _print(run(a.config, a.samples, a.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
