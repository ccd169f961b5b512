"""Forward-simulation evaluation of trained policies: report.json + gait-cycle plots.

Stage 1: `seconds_walked`, `joint_rmse_deg` (mean over joints) and per joint, `grf_vertical_corr`
(right vertical GRF vs the measured one, by gait phase). Stage 2: `ankle_rmse_deg`,
`ankle_rmse_unassisted_deg`, `seconds_walked`, `peak_phri_bw`, torque timing, and the observation
masking relevance (mean |change of action| when each observation is set to 0).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from training.config import EnvConfig
from training.envs import Stage1Env, Stage2Env
from training.observations import HUMAN_ANGLE_JOINTS
from training.sim_adapter import HUMAN_JOINTS

Policy = Callable[[np.ndarray], np.ndarray]


def load_policy(path: str | Path) -> Policy:
    """An ONNX artifact (onnxruntime) or an SB3 SAC .zip (deterministic) as obs -> action."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"policy {p} not found; pass an .onnx artifact or an SB3 .zip checkpoint")
    if p.suffix == ".onnx":
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        sess = ort.InferenceSession(str(p), so, providers=["CPUExecutionProvider"])
        name_in, name_out = sess.get_inputs()[0].name, sess.get_outputs()[0].name

        def run(obs: np.ndarray) -> np.ndarray:
            return np.asarray(sess.run([name_out], {name_in: obs.reshape(1, -1).astype(np.float32)})[0]).reshape(-1)
        return run
    if p.suffix == ".zip":
        from stable_baselines3 import SAC

        model = SAC.load(p, device="cpu")
        n_model = int(model.observation_space.shape[0])
        actor_obs = getattr(model.policy, "actor_obs", None)      # training.fast_sac.AsymmetricSACPolicy

        def run_zip(obs: np.ndarray) -> np.ndarray:
            o = np.asarray(obs, dtype=np.float32).reshape(-1)
            if actor_obs is not None and o.size == actor_obs < n_model:   # device obs only: the actor reads no more
                o = np.concatenate([o, np.zeros(n_model - o.size, np.float32)])
            return np.asarray(model.predict(o, deterministic=True)[0]).reshape(-1)
        return run_zip
    raise ValueError(f"unknown policy format {p.suffix!r}: use .onnx or .zip")


def _phase_bins(phase: np.ndarray, values: np.ndarray, bins: int = 50) -> np.ndarray:
    idx = np.minimum((phase * bins).astype(int), bins - 1)
    out = np.full((bins,) + values.shape[1:], np.nan)
    for b in range(bins):
        sel = idx == b
        if sel.any():
            out[b] = values[sel].mean(axis=0)
    return out


def _rollout_stage2(env: Stage2Env, policy: Policy | None, duration_s: float) -> dict:
    obs, _ = env.reset(seed=0)
    rec = {k: [] for k in ("t", "phase", "ankle", "ankle_ref", "action", "torque", "phri_x", "phri_y", "obs",
                           "grf_r", "grf_l", "residual")}
    n = int(round(duration_s / env.cfg.control_dt))
    walked = 0.0
    for _ in range(n):
        a = policy(obs) if policy is not None else np.zeros(1)
        rec["obs"].append(obs.copy())
        obs, _r, term, _trunc, info = env.step(a)
        q_ref, _ = env.reference_state(env.t)
        rec["t"].append(env.t)
        rec["phase"].append(float(env.ref.phase(env.t)))
        rec["ankle"].append(float(env.sim.q()[env._ankle]))
        rec["ankle_ref"].append(float(q_ref[env._ankle]))
        rec["action"].append(float(np.clip(np.asarray(a).reshape(-1)[0], 0, 1)))
        rec["torque"].append(info["assist_torque"])
        cf = env.sim.cuff_force() / env.sim.body_weight_n
        rec["phri_x"].append(float(cf[0]))
        rec["phri_y"].append(float(cf[1]))
        g_r, g_l = env.sim.grf()
        rec["grf_r"].append(g_r[1] / env.sim.body_weight_n)
        rec["grf_l"].append(g_l[1] / env.sim.body_weight_n)
        rec["residual"].append(np.abs(info["residual"]))
        if term:
            break
        walked = env.steps * env.cfg.control_dt
    return {k: np.array(v) for k, v in rec.items()} | {"walked": walked}


def _grf_peaks(r: dict, dt: float, skip_s: float = 0.5) -> dict[str, float] | None:
    """{"right", "left"}: peak vertical GRF (BW) of a rollout after `skip_s` (the reset's landing transient)."""
    k = int(round(skip_s / dt))
    if len(r["grf_r"]) <= k:
        return None
    return {"right": float(np.max(r["grf_r"][k:])), "left": float(np.max(r["grf_l"][k:]))}


def masking_relevance(policy: Policy, observations: np.ndarray, names) -> dict[str, float]:
    """Mean |a(obs with feature i set to 0) - a(obs)| over recorded observations, per feature."""
    base = np.array([policy(o)[0] for o in observations])
    out = {}
    for i, n in enumerate(names):
        masked = observations.copy()
        masked[:, i] = 0.0
        out[n] = float(np.mean(np.abs(np.array([policy(o)[0] for o in masked]) - base)))
    return out


def torque_timing(env: Stage2Env, rec: dict, threshold: float = 0.2) -> dict:
    """When the assist acts: phase bins (50) where |torque| >= threshold * its peak, split into the
    reference's right stance (measured right vertical GRF > 5 % of its peak) and swing; pHRI peaks per
    part. Phases in 0..1 of the gait cycle (0 = right heel strike)."""
    if not rec["t"].size:
        return {}
    bins = np.abs(_phase_bins(rec["phase"], rec["torque"]))
    ph = np.arange(len(bins)) / len(bins)
    grf = np.array([env.ref.at_phase(p).grf_r[1] for p in ph])
    stance = grf > 0.05 * grf.max()
    peak = float(np.nanmax(bins)) if np.isfinite(bins).any() else 0.0
    on = np.isfinite(bins) & (bins >= threshold * peak) & (peak > 0)
    phri = np.sqrt(rec["phri_x"] ** 2 + rec["phri_y"] ** 2)
    st = np.interp(rec["phase"], ph, stance.astype(float), period=1.0) > 0.5
    total = float(np.nansum(bins))
    return {
        "threshold_of_peak": threshold,
        "active_phases": [round(float(p), 3) for p in ph[on]],
        "active_fraction_stance": float(on[stance].mean()) if stance.any() else None,
        "active_fraction_swing": float(on[~stance].mean()) if (~stance).any() else None,
        "torque_share_swing": float(np.nansum(bins[~stance]) / total) if total > 0 else 0.0,
        "reference_toe_off_phase": float(ph[stance][-1] + 1.0 / len(ph)) if stance.any() else None,
        "peak_torque_phase": float(ph[int(np.nanargmax(bins))]) if peak > 0 else None,
        "_peak_phri_stance_bw": float(phri[st].max()) if st.any() else 0.0,
        "_peak_phri_swing_bw": float(phri[~st].max()) if (~st).any() else 0.0,
    }


def evaluate_stage2(policy_path: str | Path, severity: float, out: str | Path, duration_s: float = 10.0,
                    env_cfg: EnvConfig | None = None) -> dict:
    from policy_export.contract import ORTHOSIS_OBSERVATION_NAMES

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = dataclasses.replace(env_cfg or EnvConfig(), soleus_weakness_pct=float(severity), random_init_phase=False,
                              max_episode_s=duration_s + 1.0)
    policy = load_policy(policy_path)
    from training.envs import make_env

    env = make_env("stage2", cfg)                   # env.physics: hil -> training.envs_hil_stage2
    assisted = _rollout_stage2(env, policy, duration_s)
    unassisted = _rollout_stage2(env, None, duration_s)

    def rmse(r):
        return float(np.rad2deg(np.sqrt(np.mean((r["ankle"] - r["ankle_ref"]) ** 2)))) if r["ankle"].size else float("nan")

    torque_bins = _phase_bins(assisted["phase"], assisted["torque"])
    sub = assisted["obs"][:: max(1, len(assisted["obs"]) // 400)]
    relevance = masking_relevance(policy, sub, ORTHOSIS_OBSERVATION_NAMES) if len(sub) else {}
    timing = torque_timing(env, assisted)
    report = {
        "stage": "stage2", "policy": str(policy_path), "soleus_weakness_pct": float(severity),
        "duration_s": duration_s, "seconds_walked": assisted["walked"],
        "seconds_walked_unassisted": unassisted["walked"],
        "ankle_rmse_deg": rmse(assisted), "ankle_rmse_unassisted_deg": rmse(unassisted),
        "peak_phri_bw": float(np.max(np.abs(np.concatenate([assisted["phri_x"], assisted["phri_y"]])))) if assisted["t"].size else 0.0,
        "phri_model": env.sim.pHRI_model,
        "peak_assist_torque_nm": float(np.min(assisted["torque"])) if assisted["t"].size else 0.0,
        "peak_assist_phase": float(np.nanargmin(torque_bins) / len(torque_bins)) if np.isfinite(torque_bins).any() else None,
        "mean_action": float(np.mean(assisted["action"])) if assisted["t"].size else 0.0,
        # vertical GRF peaks after the first 0.5 s (the landing right after the reset is excluded), BW
        "peak_grf_bw": _grf_peaks(assisted, env.cfg.control_dt),
        "peak_grf_unassisted_bw": _grf_peaks(unassisted, env.cfg.control_dt),
        "torque_timing": timing,
        "peak_phri_stance_bw": timing.pop("_peak_phri_stance_bw", None),
        "peak_phri_swing_bw": timing.pop("_peak_phri_swing_bw", None),
        "ankle_mean_error_deg": float(np.rad2deg(np.mean(assisted["ankle"] - assisted["ankle_ref"]))) if assisted["t"].size else None,
        "ankle_mean_error_unassisted_deg": float(np.rad2deg(np.mean(unassisted["ankle"] - unassisted["ankle_ref"]))) if unassisted["t"].size else None,
        "obs_delay_s": cfg.obs_delay_s, "actuator_delay_s": cfg.actuator_delay_s,
        "body_weight_n": env.sim.body_weight_n,
        "human_driver": env.driver_name, "human_driver_residual_mean_abs": (
            np.mean(assisted["residual"], axis=0).tolist() if assisted["t"].size else None),
        "model": getattr(env, "model_description",
                         "training.sim_adapter stand-in (MuJoCo soft foot contact, cable-equivalent orthosis, no EFM)"),
        "masking_relevance": relevance,
        "gait_cycle": {                     # 50 phase bins (0..98 %), NaN where no sample
            "ankle_deg": np.rad2deg(_phase_bins(assisted["phase"], assisted["ankle"])).tolist() if assisted["t"].size else [],
            "ankle_unassisted_deg": np.rad2deg(_phase_bins(unassisted["phase"], unassisted["ankle"])).tolist() if unassisted["t"].size else [],
            "assist_torque_nm": torque_bins.tolist() if assisted["t"].size else [],
            "phri_x_bw": _phase_bins(assisted["phase"], assisted["phri_x"]).tolist() if assisted["t"].size else [],
            "phri_y_bw": _phase_bins(assisted["phase"], assisted["phri_y"]).tolist() if assisted["t"].size else [],
            "action": _phase_bins(assisted["phase"], assisted["action"]).tolist() if assisted["t"].size else [],
            "grf_r_vertical_bw": _phase_bins(assisted["phase"], assisted["grf_r"]).tolist() if assisted["t"].size else [],
            "grf_r_vertical_unassisted_bw": _phase_bins(unassisted["phase"], unassisted["grf_r"]).tolist() if unassisted["t"].size else [],
        },
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=True).replace("NaN", "null"))
    _plot_stage2(out, env, assisted, unassisted)
    return report


def _plot_stage2(out: Path, env: Stage2Env, a: dict, u: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ph = np.linspace(0, 1, 50, endpoint=False)
    ref_ankle = np.array([env.ref.at_phase(p).joint("ankle_angle_r") for p in ph])
    ref_moment = np.array([env.ref.at_phase(p).moments[2] for p in ph])
    fig, ax = plt.subplots(1, 4, figsize=(18, 4))
    ax[0].plot(ph * 100, np.rad2deg(ref_ankle), "k--", label="reference")
    for r, lab in ((a, "assisted"), (u, "no assistance")):
        if r["t"].size:
            ax[0].plot(ph * 100, np.rad2deg(_phase_bins(r["phase"], r["ankle"])), label=lab)
    ax[0].set(xlabel="gait cycle %", ylabel="right ankle angle (deg)", title="Ankle angle (Fig. 6)")
    ax[0].legend()
    if a["t"].size:
        ax[1].plot(ph * 100, _phase_bins(a["phase"], a["torque"]), label="assistive torque")
    ax[1].plot(ph * 100, ref_moment, "--", label="healthy ankle moment (ID)")
    ax[1].set(xlabel="gait cycle %", ylabel="N*m", title="Assistive torque (Fig. 8)")
    ax[1].legend()
    if a["t"].size:
        ax[2].plot(ph * 100, _phase_bins(a["phase"], a["phri_x"]), label="pHRI x")
        ax[2].plot(ph * 100, _phase_bins(a["phase"], a["phri_y"]), label="pHRI y")
    ax[2].set(xlabel="gait cycle %", ylabel="BW", title="pHRI (Fig. 9, cable-equivalent)")
    ax[2].legend()
    bw = env.sim.body_weight_n
    ax[3].plot(ph * 100, [env.ref.at_phase(p).grf_r[1] / bw for p in ph], "k--", label="measured (reference)")
    for r, lab in ((a, "assisted"), (u, "no assistance")):
        if r["t"].size:
            ax[3].plot(ph * 100, _phase_bins(r["phase"], r["grf_r"]), label=lab)
    ax[3].set(xlabel="gait cycle %", ylabel="BW", title="Right vertical GRF (Fig. 6)")
    ax[3].legend()
    fig.tight_layout()
    fig.savefig(out / "stage2_gait.png", dpi=90)
    plt.close(fig)


def evaluate_stage1(policy_path: str | Path, out: str | Path, duration_s: float = 10.0,
                    env_cfg: EnvConfig | None = None, residual_scale: float = 0.0,
                    plant_check_s: float = 2.0) -> dict:
    """Forward-simulate pi_human for `duration_s` from the reference state at phase 0 with NO pelvis
    support (unless `residual_scale` > 0, reported as such); write report.json + stage1_gait.png."""
    from hil_sim.reference import MOMENTS

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = dataclasses.replace(env_cfg or EnvConfig(), soleus_weakness_pct=0.0, random_init_phase=False,
                              residual_scale=float(residual_scale), max_episode_s=duration_s + 1.0)
    policy = load_policy(policy_path)
    from training.envs import make_env

    env = make_env("stage1", cfg)
    obs, _ = env.reset(seed=0)
    mom_dof = env.sim.dadr[[HUMAN_JOINTS.index(j) for j in MOMENTS]]
    rec: dict[str, list] = {k: [] for k in ("q", "q_ref", "phase", "grf_r", "grf_l", "moment", "reward")}
    walked = 0.0
    fell = False
    for _ in range(int(round(duration_s / cfg.control_dt))):
        obs, r, term, _tr, _info = env.step(policy(obs))
        if term:
            fell = True
            break
        walked = env.steps * cfg.control_dt
        q_ref, _ = env.reference_state(env.t)
        rec["q"].append(env.sim.q()[env._ang])
        rec["q_ref"].append(q_ref[env._ang])
        rec["phase"].append(float(env.ref.phase(env.t)))
        gr, gl = env.sim.grf()
        rec["grf_r"].append(gr)
        rec["grf_l"].append(gl)
        rec["moment"].append(env.sim.data.qfrc_actuator[mom_dof].copy())     # muscle joint moments
        rec["reward"].append(r)
    R = {k: np.array(v) for k, v in rec.items()}
    q, qr, ph = R["q"], R["q_ref"], R["phase"]
    per_joint = {j: float(np.rad2deg(np.sqrt(np.mean((q[:, i] - qr[:, i]) ** 2)))) if len(q) else float("nan")
                 for i, j in enumerate(HUMAN_ANGLE_JOINTS)}
    grid = np.linspace(0, 1, 50, endpoint=False)
    meas_r = np.array([env.ref.at_phase(p).grf_r for p in grid])           # (50, 2) [horizontal, vertical]
    corr = float("nan")
    sim_grf_bins = _phase_bins(ph, R["grf_r"]) if len(ph) else np.full((50, 2), np.nan)
    if len(ph) > 20:
        ok = np.isfinite(sim_grf_bins[:, 1])
        if ok.sum() > 5 and np.std(sim_grf_bins[ok, 1]) > 0:
            corr = float(np.corrcoef(sim_grf_bins[ok, 1], meas_r[ok, 1])[0, 1])
    bw = env.sim.body_weight_n
    cycle = gait_cycle_errors(env, q, R["grf_r"][:, 1] / bw if len(ph) else np.zeros(0), cfg.control_dt)
    gait = {}
    if len(ph):
        gait = {
            "angles_deg": {j: np.rad2deg(_phase_bins(ph, q[:, i])).tolist() for i, j in enumerate(HUMAN_ANGLE_JOINTS)},
            "moments_nm": {j: _phase_bins(ph, R["moment"][:, i]).tolist() for i, j in enumerate(MOMENTS)},
            "grf_r_bw": (sim_grf_bins / bw).tolist(), "grf_l_bw": (_phase_bins(ph, R["grf_l"]) / bw).tolist(),
            "bins_filled": int(np.isfinite(sim_grf_bins[:, 1]).sum()),
        }
    report = {"stage": "stage1", "policy": str(policy_path), "duration_s": duration_s, "seconds_walked": walked,
              "fell": fell, "joint_rmse_deg": float(np.nanmean(list(per_joint.values()))),
              "joint_rmse_deg_per_joint": per_joint, "grf_vertical_corr": corr,
              "residual_support": float(residual_scale),
              "gait_cycle_normalised": cycle,
              "mean_reward_eq2": float(np.mean(R["reward"])) if len(R["reward"]) else 0.0,
              "model": getattr(env, "model_description", "training.sim_adapter stand-in (MuJoCo soft foot contact)"),
              "done_when": {"walks_10s": bool(walked >= 10.0 - 1e-9 and not fell),
                            "rmse_le_5deg": bool(np.nanmean(list(per_joint.values())) <= 5.0),
                            "grf_corr_ge_0_9": bool(corr >= 0.9), "no_residual": float(residual_scale) == 0.0},
              "gait_cycle": gait}
    if Path(policy_path).suffix == ".onnx" and plant_check_s > 0:
        report["hil_plant_check"] = plant_check(policy_path, plant_check_s, path_points=cfg.path_points,
                                                orthosis=bool(cfg.stage1_orthosis and cfg.physics == "hil"))
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=True).replace("NaN", "null"))
    if len(ph):
        _plot_stage1(out, env, R, bw)
    return report


def own_cycle_phase(env, grf_r_bw: np.ndarray, on_bw: float = 0.1, off_bw: float = 0.02):
    """Right heel strikes (sample indices: right vertical GRF, BW, rising above `on_bw` after it was below
    `off_bw`) and, for the samples of complete cycles, their indices and gait phase 0..1 by the walker's
    own cycle, a strike placed where the reference's measured GRF crosses `on_bw`."""
    strikes, lifted = [], False
    for k in range(len(grf_r_bw)):
        if grf_r_bw[k] < off_bw:
            lifted = True
        elif lifted and grf_r_bw[k] > on_bw:
            strikes.append(k)
            lifted = False
    if len(strikes) < 2:
        return strikes, np.zeros(0, dtype=int), np.zeros(0)
    fine = np.linspace(0, 1, 1000, endpoint=False)
    g_ref = np.array([env.ref.at_phase(p).grf_r[1] for p in fine]) / float(env.ref.body_weight_n)
    up = np.flatnonzero((g_ref > on_bw) & (np.roll(g_ref, 1) <= on_bw))
    p0 = float(fine[up[0]]) if up.size else 0.0
    idx, phase = [], []
    for a, b in zip(strikes[:-1], strikes[1:], strict=True):
        idx.extend(range(a, b))
        phase.extend((p0 + (np.arange(a, b) - a) / (b - a)) % 1.0)
    return strikes, np.array(idx, dtype=int), np.array(phase)


def gait_cycle_errors(env, q: np.ndarray, grf_r_bw: np.ndarray, dt: float, on_bw: float = 0.1,
                      off_bw: float = 0.02) -> dict:
    """Joint RMSE and right vertical GRF correlation with each sample placed by the walker's OWN gait
    cycle (0..1 between successive right heel strikes: right vertical GRF rising above `on_bw` after
    it was below `off_bw`, placed where the reference's measured GRF crosses `on_bw`), against the
    reference at that cycle phase: the time normalisation of gait
    analysis (Fig. 5), which separates the shape of the gait from its cadence. The clock-time keys of
    the report (`joint_rmse_deg`, `grf_vertical_corr`) stay the issue's measure; this is a diagnostic.
    `q` (n, 7) HUMAN_ANGLE_JOINTS (rad), `grf_r_bw` (n,) per control period `dt` (s)."""
    strikes, idx, phase = own_cycle_phase(env, grf_r_bw, on_bw, off_bw)
    out = {"right_heel_strikes": len(strikes), "cycles": max(0, len(strikes) - 1)}
    if len(strikes) < 2:
        return out | {"joint_rmse_deg": None, "joint_rmse_deg_per_joint": None, "grf_vertical_corr": None}
    period = float(env.ref.period)
    q_ref = np.array([env.reference_state(p * period)[0][env._ang] for p in phase])
    rm = np.degrees(np.sqrt(np.mean((q[idx] - q_ref) ** 2, axis=0)))
    grid = np.linspace(0, 1, 50, endpoint=False)
    meas = np.array([env.ref.at_phase(p).grf_r[1] for p in grid])
    sim = _phase_bins(phase, grf_r_bw[idx])
    ok = np.isfinite(sim)
    corr = float(np.corrcoef(sim[ok], meas[ok])[0, 1]) if ok.sum() > 5 and np.std(sim[ok]) > 0 else None
    cycle_s = np.diff(strikes) * dt
    return out | {"cycle_s_mean": float(np.mean(cycle_s)), "reference_cycle_s": period,
                  "joint_rmse_deg": float(np.mean(rm)),
                  "joint_rmse_deg_per_joint": {j: float(v) for j, v in zip(HUMAN_ANGLE_JOINTS, rm, strict=True)},
                  "grf_vertical_corr": corr}


def plant_check(policy_path: str | Path, duration_s: float = 2.0, path_points: str = "joints",
                orthosis: bool = False) -> dict:
    """Driver (a) in the HIL physics (hil_sim MujocoPlant: Hunt-Crossley feet, healthy; `path_points`
    "joints" or "kinematic"; `orthosis`: attached, actuator off), started on the reference state, no
    support: seconds before `plant.fallen`, wall time."""
    import time

    from hil_sim.drivers import OnnxPolicyDriver
    from hil_sim.model import ModelVariant, build_model
    from hil_sim.physics_plant import MujocoPlant
    from training.envs import shared_reference

    variant = ModelVariant(weakness={}, orthosis=bool(orthosis))
    model = build_model(variant) if path_points == "joints" else MujocoPlant(variant, path_points=path_points).model
    drv = OnnxPolicyDriver(str(policy_path), reference=shared_reference(), model=model)
    plant = MujocoPlant(variant, driver=drv, path_points=path_points)
    drv.attach(plant)
    plant.reset()
    n = int(round(duration_s / plant.dt))
    t0 = time.perf_counter()
    steps = 0
    while steps < n and not plant.fallen:
        plant.step(1)
        steps += 1
    k = steps
    desc = f"hil_sim.physics_plant.MujocoPlant (healthy, {'orthosis, actuator off' if orthosis else 'no orthosis'}, " \
           f"path points: {path_points})"
    return {"plant": desc, "duration_s": duration_s,
            "seconds_before_fall": round(k * plant.dt, 4), "fell": bool(plant.fallen),
            "wall_s": round(time.perf_counter() - t0, 2)}


def _plot_stage1(out: Path, env: Stage1Env, R: dict, bw: float) -> None:
    """Fig. 5-like gait-cycle plots: joint angles, joint moments, GRFs against reference / measured."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil_sim.reference import MOMENTS

    grid = np.linspace(0, 1, 50, endpoint=False)
    ref = [env.ref.at_phase(p) for p in grid]
    x = grid * 100
    ph = R["phase"]
    # the same samples placed by the walker's own heel strikes (gait analysis' time normalisation)
    _s, oi, oph = own_cycle_phase(env, R["grf_r"][:, 1] / bw)

    def own(values):
        return _phase_bins(oph, values[oi]) if len(oi) else np.full((50,) + values.shape[1:], np.nan)

    fig, ax = plt.subplots(3, 7, figsize=(24, 9))
    for i, j in enumerate(HUMAN_ANGLE_JOINTS):
        a = ax[0, i]
        a.plot(x, np.rad2deg([r.joint(j) for r in ref]), "k--", label="reference (CMC)")
        a.plot(x, np.rad2deg(_phase_bins(ph, R["q"][:, i])), label="pi_human (clock phase)")
        a.plot(x, np.rad2deg(own(R["q"][:, i])), ":", label="pi_human (own gait cycle)")
        a.set(title=f"{j} angle", xlabel="gait cycle %", ylabel="deg")
    ax[0, 0].legend(fontsize=7)
    for i, j in enumerate(MOMENTS):
        a = ax[1, i]
        a.plot(x, [r.moments[i] for r in ref], "k--", label="inverse dynamics")
        a.plot(x, _phase_bins(ph, R["moment"][:, i]), label="pi_human (muscles, clock phase)")
        a.plot(x, own(R["moment"][:, i]), ":", label="pi_human (own gait cycle)")
        a.set(title=f"{j} moment", xlabel="gait cycle %", ylabel="N*m")
    ax[1, 0].legend(fontsize=7)
    ax[1, 6].axis("off")
    for k, (side, key) in enumerate((("right", "grf_r"), ("left", "grf_l"))):
        for c, comp in enumerate(("horizontal", "vertical")):
            a = ax[2, 2 * k + c]
            a.plot(x, [getattr(r, key)[c] / bw for r in ref], "k--", label="measured (force plate)")
            a.plot(x, _phase_bins(ph, R[key][:, c]) / bw, label="pi_human (clock phase)")
            a.plot(x, own(R[key][:, c]) / bw, ":", label="pi_human (own gait cycle)")
            a.set(title=f"{side} GRF {comp}", xlabel="gait cycle %", ylabel="BW")
    ax[2, 0].legend(fontsize=7)
    a = ax[2, 4]
    t = np.arange(len(ph)) * env.cfg.control_dt
    a.plot(t, R["grf_r"][:, 1] / bw, label="right")
    a.plot(t, R["grf_l"][:, 1] / bw, label="left")
    a.set(title="vertical GRF over time", xlabel="s", ylabel="BW")
    a.legend(fontsize=7)
    ax[2, 5].axis("off")
    ax[2, 6].axis("off")
    fig.suptitle(f"pi_human, {t[-1] if len(t) else 0:.2f} s walked (Fig. 5 style)")
    fig.tight_layout()
    fig.savefig(out / "stage1_gait.png", dpi=80)
    plt.close(fig)


def plot_severities(report_paths, out_png: str | Path) -> None:
    """One figure across severities (Fig. 6/8/9 style) from Stage 2 report.json files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil_sim.reference import ReferenceGait

    ref = ReferenceGait()
    ph = np.linspace(0, 100, 50, endpoint=False)
    fig, ax = plt.subplots(1, 5, figsize=(22, 4))
    ax[0].plot(ph, [np.rad2deg(ref.at_phase(p / 100).joint("ankle_angle_r")) for p in ph], "k--", label="reference")
    bw = json.loads(Path(report_paths[0]).read_text()).get("body_weight_n") if report_paths else None
    grf_ref = np.array([ref.at_phase(p / 100).grf_r[1] for p in ph])
    ax[4].plot(ph, grf_ref / bw if bw else grf_ref / grf_ref.max(), "k--",
               label="measured (reference)" if bw else "measured (peak = 1)")
    ax[1].plot(ph, [ref.at_phase(p / 100).moments[2] for p in ph], "k--", label="healthy ankle moment (ID)")
    for path in report_paths:
        rep = json.loads(Path(path).read_text())
        gc, w = rep["gait_cycle"], rep["soleus_weakness_pct"]
        f = lambda v: np.array([np.nan if x is None else x for x in v], dtype=float)  # noqa: E731
        line, = ax[0].plot(ph, f(gc["ankle_deg"]), label=f"assisted w={w:g}%")
        ax[0].plot(ph, f(gc["ankle_unassisted_deg"]), ":", color=line.get_color(), label=f"no assistance w={w:g}%")
        ax[1].plot(ph, f(gc["assist_torque_nm"]), color=line.get_color(), label=f"assist w={w:g}%")
        ax[2].plot(ph, f(gc["phri_x_bw"]), color=line.get_color(), label=f"x, w={w:g}%")
        ax[3].plot(ph, f(gc["action"]), color=line.get_color(), label=f"w={w:g}%")
        if gc.get("grf_r_vertical_bw"):
            ax[4].plot(ph, f(gc["grf_r_vertical_bw"]), color=line.get_color(), label=f"assisted w={w:g}%")
            ax[4].plot(ph, f(gc["grf_r_vertical_unassisted_bw"]), ":", color=line.get_color(),
                       label=f"no assistance w={w:g}%")
    for a, title, yl in zip(ax, ("Right ankle (Fig. 6)", "Assistive torque (Fig. 8)", "pHRI x (Fig. 9)", "Action",
                                 "Right vertical GRF (Fig. 6)"), ("deg", "N*m", "BW", "0..1", "BW")):
        a.set(title=title, xlabel="gait cycle %", ylabel=yl)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
