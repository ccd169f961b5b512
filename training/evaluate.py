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
        return lambda obs: np.asarray(model.predict(obs, deterministic=True)[0]).reshape(-1)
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
                           "grf_r", "residual")}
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
        rec["grf_r"].append(env.sim.grf()[0][1] / env.sim.body_weight_n)
        rec["residual"].append(np.abs(info["residual"]))
        if term:
            break
        walked = env.steps * env.cfg.control_dt
    return {k: np.array(v) for k, v in rec.items()} | {"walked": walked}


def masking_relevance(policy: Policy, observations: np.ndarray, names) -> dict[str, float]:
    """Mean |a(obs with feature i set to 0) - a(obs)| over recorded observations, per feature."""
    base = np.array([policy(o)[0] for o in observations])
    out = {}
    for i, n in enumerate(names):
        masked = observations.copy()
        masked[:, i] = 0.0
        out[n] = float(np.mean(np.abs(np.array([policy(o)[0] for o in masked]) - base)))
    return out


def evaluate_stage2(policy_path: str | Path, severity: float, out: str | Path, duration_s: float = 10.0,
                    env_cfg: EnvConfig | None = None) -> dict:
    from policy_export.contract import ORTHOSIS_OBSERVATION_NAMES

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = dataclasses.replace(env_cfg or EnvConfig(), soleus_weakness_pct=float(severity), random_init_phase=False,
                              max_episode_s=duration_s + 1.0)
    policy = load_policy(policy_path)
    env = Stage2Env(cfg)
    assisted = _rollout_stage2(env, policy, duration_s)
    unassisted = _rollout_stage2(env, None, duration_s)

    def rmse(r):
        return float(np.rad2deg(np.sqrt(np.mean((r["ankle"] - r["ankle_ref"]) ** 2)))) if r["ankle"].size else float("nan")

    torque_bins = _phase_bins(assisted["phase"], assisted["torque"])
    sub = assisted["obs"][:: max(1, len(assisted["obs"]) // 400)]
    relevance = masking_relevance(policy, sub, ORTHOSIS_OBSERVATION_NAMES) if len(sub) else {}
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
        "human_driver": env.driver_name, "human_driver_residual_mean_abs": (
            np.mean(assisted["residual"], axis=0).tolist() if assisted["t"].size else None),
        "model": "training.sim_adapter stand-in (MuJoCo soft foot contact, cable-equivalent orthosis, no EFM)",
        "masking_relevance": relevance,
        "gait_cycle": {                     # 50 phase bins (0..98 %), NaN where no sample
            "ankle_deg": np.rad2deg(_phase_bins(assisted["phase"], assisted["ankle"])).tolist() if assisted["t"].size else [],
            "ankle_unassisted_deg": np.rad2deg(_phase_bins(unassisted["phase"], unassisted["ankle"])).tolist() if unassisted["t"].size else [],
            "assist_torque_nm": torque_bins.tolist() if assisted["t"].size else [],
            "phri_x_bw": _phase_bins(assisted["phase"], assisted["phri_x"]).tolist() if assisted["t"].size else [],
            "phri_y_bw": _phase_bins(assisted["phase"], assisted["phri_y"]).tolist() if assisted["t"].size else [],
            "action": _phase_bins(assisted["phase"], assisted["action"]).tolist() if assisted["t"].size else [],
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
    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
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
    fig.tight_layout()
    fig.savefig(out / "stage2_gait.png", dpi=90)
    plt.close(fig)


def evaluate_stage1(policy_path: str | Path, out: str | Path, duration_s: float = 10.0,
                    env_cfg: EnvConfig | None = None) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = dataclasses.replace(env_cfg or EnvConfig(), soleus_weakness_pct=0.0, random_init_phase=False,
                              residual_scale=0.0, max_episode_s=duration_s + 1.0)
    policy = load_policy(policy_path)
    env = Stage1Env(cfg)
    obs, _ = env.reset(seed=0)
    q_l, qr_l, ph_l, grf_l = [], [], [], []
    walked = 0.0
    for _ in range(int(round(duration_s / cfg.control_dt))):
        obs, _r, term, _tr, _info = env.step(policy(obs))
        if term:
            break
        walked = env.steps * cfg.control_dt
        q_ref, _ = env.reference_state(env.t)
        q_l.append(env.sim.q()[env._ang])
        qr_l.append(q_ref[env._ang])
        ph_l.append(float(env.ref.phase(env.t)))
        grf_l.append(env.sim.grf()[0][1])
    q, qr, ph, grf = (np.array(x) for x in (q_l, qr_l, ph_l, grf_l))
    per_joint = {j: float(np.rad2deg(np.sqrt(np.mean((q[:, i] - qr[:, i]) ** 2)))) if len(q) else float("nan")
                 for i, j in enumerate(HUMAN_ANGLE_JOINTS)}
    corr = float("nan")
    if len(ph) > 20:
        sim_bins = _phase_bins(ph, grf)
        meas = np.array([env.ref.at_phase(p).grf_r[1] for p in np.linspace(0, 1, 50, endpoint=False)])
        ok = np.isfinite(sim_bins)
        if ok.sum() > 5 and np.std(sim_bins[ok]) > 0:
            corr = float(np.corrcoef(sim_bins[ok], meas[ok])[0, 1])
    report = {"stage": "stage1", "policy": str(policy_path), "duration_s": duration_s, "seconds_walked": walked,
              "joint_rmse_deg": float(np.nanmean(list(per_joint.values()))), "joint_rmse_deg_per_joint": per_joint,
              "grf_vertical_corr": corr, "residual_support": 0.0}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


def plot_severities(report_paths, out_png: str | Path) -> None:
    """One figure across severities (Fig. 6/8/9 style) from Stage 2 report.json files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil_sim.reference import ReferenceGait

    ref = ReferenceGait()
    ph = np.linspace(0, 100, 50, endpoint=False)
    fig, ax = plt.subplots(1, 4, figsize=(18, 4))
    ax[0].plot(ph, [np.rad2deg(ref.at_phase(p / 100).joint("ankle_angle_r")) for p in ph], "k--", label="reference")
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
    for a, title, yl in zip(ax, ("Right ankle (Fig. 6)", "Assistive torque (Fig. 8)", "pHRI x (Fig. 9)", "Action"),
                            ("deg", "N*m", "BW", "0..1")):
        a.set(title=title, xlabel="gait cycle %", ylabel=yl)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
