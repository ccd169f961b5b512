"""Distil the receding-horizon iLQR teacher (`training.stage1_mpc`) into the pi_human actor (issue 6).

The student is the exported pi_human's network (37 -> [400, 300] ReLU -> 18, an SB3 SAC actor as
`training.bc` fits it), trained by behaviour cloning on the teacher's record (`teacher.npz`, or a run's
`checkpoint.npz` while it is still walking: its rec_* arrays), with two cheap ways to cover the states
the student will visit, neither of which calls the MPC:

* local-feedback augmentation: for each recorded period i, states x0_i + d (d Gaussian in the 7 eval
  joint angles, their velocities, the pelvis forward speed and the 18 activations; the knee translations
  follow the knee angle through the model's joint equalities, the orthosis joint follows the ankle), their
  observation computed by putting the plant in that state (`StateSetter`: qpos / qvel / act, path points,
  kinematics, the Hunt-Crossley foot law for the GRF entries), labelled clip(u0_i + K0_i d, 0, 1) with the
  plan's first-stage feedback gain K0_i.
* cheap DAgger: the student drives the plant, from the phase-0 reference state and from recorded teacher
  states at random periods; each visited state x at period i is labelled clip(u0_i + K0_i (x - x0_i)) by the
  clock-matched teacher period while x is near x0_i (every perturbed component within `near` of its
  sigma, pelvis tx / ty within `near_tx_m` / `near_ty_m`); the segment stops at the first state beyond that,
  on a fall, or at the end of the record. Refit on everything so far, repeat.
* optionally (`mpc_labels` N per round): the segments drive on for `mpc_after_s` past the first state
  beyond the teacher's neighbourhood, and N of those states are labelled by a re-plan of the MPC itself
  (`MpcLabeller`: the record's weights / options, warm-started with the recorded controls), ~0.5-1 CPU s
  each. The local feedback law alone does not hold the walk: u0 + K0 (x - x0) driven from a perturbed
  teacher state (1 deg, 10 deg/s) or with 0.02 control noise falls within ~1 s, as the open-loop replay
  does (the teacher walks because it re-plans every period), so labels far from x0 need the re-plan.

After each fit the student walks alone from phase 0 (the `afo-train eval stage1` start, 10 s cap) with
the eval's clock metrics (`training.stage1_mpc.walk_metrics_clock`); the round that walks longest (ties:
lower clock RMSE) is kept as `best.zip`. The selection is on the eval's own start condition: say so where
reported.

`python -m training.stage1_distill --teacher runs/mpc/T10/teacher.npz --out runs/distill/T10`
(writes round_K.zip per round, best.zip, summary.json, data.npz; `--resume --rounds N` goes on to round N).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import mujoco
import numpy as np

from training.stage1_mpc import DEFAULT_CONFIG, make_env, walk_metrics_clock
from training.trajopt import plant_state, set_plant_state

KEYS = ("obs", "u", "t", "x0", "K0")


@dataclasses.dataclass(frozen=True)
class DistillOptions:
    aug_per_period: int = 8          # perturbed states per recorded period (0: plain BC)
    sigma_angle_deg: float = 1.0     # the 7 eval joints (pelvis tilt, hips, knees, ankles)
    sigma_vel_dps: float = 10.0      # their angular velocities
    sigma_vx_mps: float = 0.05       # pelvis forward speed
    sigma_act: float = 0.02          # muscle activations (clipped to [0, 1])
    rounds: int = 4                  # DAgger rounds after the first fit
    starts_per_round: int = 12       # DAgger segments per round from random recorded periods (+ one from phase 0)
    segment_s: float = 1.0           # their length (the phase-0 one runs to the end of the record)
    near: float = 4.0                # DAgger label while the joint angles are within near * sigma_angle_deg,
    near_tx_m: float = 0.05          # and the pelvis within this of the teacher's (forward / height)
    near_ty_m: float = 0.02
    near_vel_dps: float = 120.0      # and their velocities within this (the light ankle / foot: ~50 deg/s in 5 ms)
    near_act: float = 0.6            # and every activation within this (force is linear in it: wide)
    mpc_labels: int = 0              # per round: states beyond the teacher's neighbourhood labelled by an MPC re-plan
    mpc_after_s: float = 0.5         # candidates: the first this many seconds after a segment left the teacher
    mpc_iterations: int = 1          # iLQR iterations of such a re-plan (warm start: the recorded controls)
    epochs: int = 30                 # first fit; later rounds: epochs // 2
    min_updates: int = 3000          # at least this many gradient steps per fit (more epochs on small data)
    batch_size: int = 512
    learning_rate: float = 1e-3
    log_std: float = -1.6
    walk_limit_s: float = 10.0
    seed: int = 0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "log_std":
                continue
            if f.name in ("aug_per_period", "rounds", "starts_per_round", "seed", "mpc_labels"):
                if v < 0:
                    raise ValueError(f"DistillOptions.{f.name} must be >= 0, got {v}")
            elif not v > 0:
                raise ValueError(f"DistillOptions.{f.name} must be > 0, got {v}")


def load_teacher(path: str | Path) -> dict[str, np.ndarray]:
    """obs (n, 37), u (n, 18), t (n,), x0 (n, nx), K0 (n, 18, nx) from `teacher.npz` or a run's
    `checkpoint.npz` (rec_* arrays); a record without x0 / K0 (older runs) is a ValueError."""
    z = np.load(path, allow_pickle=False)
    pre = "rec_" if "rec_u" in z else ""
    missing = [k for k in KEYS if pre + k not in z]
    if missing:
        raise ValueError(f"{path}: no {missing} (a stage1_mpc record from before x0 / K0 were recorded?)")
    rec = {k: np.asarray(z[pre + k]) for k in KEYS}
    n = len(rec["u"])
    if any(len(v) != n for v in rec.values()) or n == 0:
        raise ValueError(f"{path}: records of unequal length or empty: {({k: len(v) for k, v in rec.items()})}")
    return rec


class StateSetter:
    """Puts a `PlantStage1Env`'s plant into a state x = (qpos, qvel, muscle act) (`PlantDynamics.state`'s
    layout) and reads the observation there; builds the perturbations d of the augmentation."""

    def __init__(self, env):
        self.env = env
        m = env.model
        self.nq, self.nv = m.nq, m.nv
        self.mus = np.asarray(env.muscle_ids)
        self.nx = self.nq + self.nv + self.mus.size
        c = env.coords
        self.ang_q = c.qadr[env._ang]                      # qpos addresses of the 7 eval joints
        self.ang_v = c.dadr[env._ang]
        self.tx_q, self.ty_q = c.qadr[c.index("pelvis_tx")], c.qadr[c.index("pelvis_ty")]
        self.tx_v = c.dadr[c.index("pelvis_tx")]
        # joint equalities (knee translations = polynomial of the knee angle; qpos0 is 0 on this model)
        self.eq = []
        for e in range(m.neq):
            if m.eq_type[e] == mujoco.mjtEq.mjEQ_JOINT and m.eq_obj2id[e] >= 0:
                j1, j2 = int(m.eq_obj1id[e]), int(m.eq_obj2id[e])
                self.eq.append((int(m.jnt_qposadr[j1]), int(m.jnt_qposadr[j2]), int(m.jnt_dofadr[j1]),
                                int(m.jnt_dofadr[j2]), m.eq_data[e, :5].copy(),
                                float(m.qpos0[m.jnt_qposadr[j1]]), float(m.qpos0[m.jnt_qposadr[j2]])))
        p = env.plant
        self.orth = (int(p._orth_q), int(p._ankle_q), int(p._orth_v), int(p._ankle_v)) if p.has_orthosis else None

    def constrained(self, x: np.ndarray) -> np.ndarray:
        """x with the equality-coupled joints (knee translations) and the orthosis joint made consistent
        with their driving joints (positions and velocities)."""
        x = np.array(x, dtype=float)
        nq = self.nq
        for q1, q2, v1, v2, c, r1, r2 in self.eq:
            s = x[q2] - r2
            x[q1] = r1 + c[0] + c[1] * s + c[2] * s ** 2 + c[3] * s ** 3 + c[4] * s ** 4
            x[nq + v1] = (c[1] + 2 * c[2] * s + 3 * c[3] * s ** 2 + 4 * c[4] * s ** 3) * x[nq + v2]
        return x

    def perturbation(self, x0: np.ndarray, rng: np.random.Generator, o: DistillOptions) -> np.ndarray:
        """A random d (x0 + d is the perturbed state, equalities kept; activations stay in [0, 1])."""
        nq = self.nq
        x = np.array(x0, dtype=float)
        x[self.ang_q] += np.deg2rad(o.sigma_angle_deg) * rng.standard_normal(self.ang_q.size)
        x[nq + self.ang_v] += np.deg2rad(o.sigma_vel_dps) * rng.standard_normal(self.ang_v.size)
        x[nq + self.tx_v] += o.sigma_vx_mps * rng.standard_normal()
        a = slice(nq + self.nv, None)
        x[a] = np.clip(x[a] + o.sigma_act * rng.standard_normal(self.mus.size), 0.0, 1.0)
        if self.orth is not None:                       # the orthosis joint moves with the ankle
            oq, aq, ov, av = self.orth
            x[oq] += x[aq] - x0[aq]
            x[nq + ov] += x[nq + av] - x0[nq + av]
        x = self.constrained(x)
        # the coupled joints of x0 itself may sit off the polynomial by solver slack: keep that slack
        x += x0 - self.constrained(x0)
        return x - x0

    def state(self) -> np.ndarray:
        return plant_state(self.env.data, self.mus)

    def set(self, x: np.ndarray, t: float | None = None, steps: int | None = None) -> np.ndarray:
        """Put the plant in state x (env time t, step count `steps` when given) and return the observation."""
        env, m, d, p = self.env, self.env.model, self.env.data, self.env.plant
        set_plant_state(d, self.mus, x)
        d.qfrc_applied[:] = 0.0
        d.qacc_warmstart[:] = 0.0
        if t is not None:
            env.t = float(t)
        if steps is not None:
            env.steps = int(steps)
            p._steps = int(steps) * int(env.substeps)
            p.time = p._steps * p.dt
            d.time = p.time
        if p._pp is not None:
            p._pp.pre(m, d)
        mujoco.mj_forward(m, d)
        if p._pp is not None:
            p._pp.post(m, d)
        p._apply_foot_contact()                          # foot_forces (the GRF entries), sites, damper slopes
        return np.nan_to_num(env.observation(), nan=0.0, posinf=0.0, neginf=0.0)


def feedback_label(u0: np.ndarray, K0: np.ndarray, d: np.ndarray) -> np.ndarray:
    """clip(u0 + K0 d, 0, 1) (the plan's local feedback policy around its start state)."""
    return np.clip(np.asarray(u0, float) + np.asarray(K0, float) @ np.asarray(d, float), 0.0, 1.0)


def augment(rec: dict, setter: StateSetter, o: DistillOptions, rng: np.random.Generator):
    """(obs, labels) of `aug_per_period` perturbed states per recorded period (see the module doc)."""
    n = len(rec["u"])
    k = int(o.aug_per_period)
    obs = np.empty((n * k, 37), np.float32)
    lab = np.empty((n * k, rec["u"].shape[1]), np.float32)
    j = 0
    for i in range(n):
        x0 = rec["x0"][i]
        for _ in range(k):
            dx = setter.perturbation(x0, rng, o)
            obs[j] = setter.set(x0 + dx, t=rec["t"][i], steps=i)
            lab[j] = feedback_label(rec["u"][i], rec["K0"][i], dx)
            j += 1
    return obs, lab


def near_scale(setter: StateSetter, o: DistillOptions) -> tuple[np.ndarray, np.ndarray]:
    """(index, limit) of the components `dagger_segment` compares with the teacher's state."""
    nq = setter.nq
    idx = [*setter.ang_q, setter.tx_q, setter.ty_q, *(nq + setter.ang_v), nq + setter.tx_v,
           *range(nq + setter.nv, setter.nx)]
    lim = np.concatenate([np.full(setter.ang_q.size, o.near * np.deg2rad(o.sigma_angle_deg)),
                          [o.near_tx_m, o.near_ty_m],
                          np.full(setter.ang_v.size, np.deg2rad(o.near_vel_dps)),
                          [o.near * o.sigma_vx_mps], np.full(setter.mus.size, o.near_act)])
    return np.asarray(idx), lim


def dagger_segment(env, setter: StateSetter, rec: dict, policy, start: int | None, steps: int,
                   o: DistillOptions, far_steps: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """The student drives from recorded period `start` (its teacher state) or, with start None, from the
    env's phase-0 reset; each visited state near the clock-matched teacher state is labelled by that
    period's feedback law. After it leaves the teacher's neighbourhood it drives on for up to `far_steps`
    periods, collecting those states unlabelled (info["far"]: (x, period, obs) for `MpcLabeller`).
    Returns (obs, labels, info: periods driven, labelled, why it stopped)."""
    n = len(rec["u"])
    if start is None:
        obs, _ = env.reset(seed=0)
        i = 0
    else:
        obs = setter.set(rec["x0"][start], t=rec["t"][start], steps=start)
        i = int(start)
    idx, lim = near_scale(setter, o)
    obs_l, lab_l, far = [], [], []
    why = "length"
    driven = 0
    left = False
    for _ in range(steps):
        if i >= n:
            why = why if left else "end of record"
            break
        x = setter.state()
        d = x - rec["x0"][i]
        if not left and np.any(np.abs(d[idx]) > lim):
            why = "left the teacher"
            left = True
        if left:
            if len(far) >= far_steps:
                break
            far.append((x, i, np.asarray(obs, np.float32)))
        else:
            obs_l.append(np.asarray(obs, np.float32))
            lab_l.append(feedback_label(rec["u"][i], rec["K0"][i], d))
        obs, _r, term, _tr, _info = env.step(policy(obs))
        driven += 1
        i += 1
        if term:
            why = "fell" if not left else "left the teacher, fell"
            break
    obs_a = np.asarray(obs_l, np.float32).reshape(-1, 37)
    lab_a = np.asarray(lab_l, np.float32).reshape(-1, rec["u"].shape[1])
    return obs_a, lab_a, {"start": start, "driven": driven, "labelled": len(obs_a), "stop": why, "far": far}


class MpcLabeller:
    """Labels a state x at recorded period i by a re-plan of the MPC teacher from it (env time t_i), warm
    started with the recorded controls u_i, u_i+1, ... (the teacher's plan there, shifted). The MPC's
    weights / options: the record's report.json when given, else `training.stage1_mpc`'s defaults."""

    def __init__(self, env, setter: StateSetter, rec: dict, report: dict | None = None, iterations: int = 1):
        from training.stage1_mpc import MpcOptions, MpcTeacher, MpcWeights

        w, op = MpcWeights(), MpcOptions()
        if report:
            w = MpcWeights(**report["weights"])
            op = MpcOptions(**report["options"])
        op = dataclasses.replace(op, iterations=int(iterations), refresh=1)
        self.weights, self.options = w, op
        self.env, self.setter, self.rec = env, setter, rec
        self.teacher = MpcTeacher(env, w, op)
        self.n = 0
        self.cpu_s = 0.0

    def label(self, x: np.ndarray, i: int) -> np.ndarray:
        c0 = time.process_time()
        rec, tch = self.rec, self.teacher
        self.setter.set(x, t=rec["t"][i], steps=i)
        U = rec["u"][i:i + tch.H]
        if len(U) < tch.H:
            U = np.vstack([U, np.repeat(rec["u"][-1:], tch.H - len(U), axis=0)])
        tch.U = np.array(U, dtype=float)
        tch._lin = None
        u = tch.act()
        self.n += 1
        self.cpu_s += time.process_time() - c0
        return np.clip(u, 0.0, 1.0)


def new_actor(seed: int = 0):
    """An SB3 SAC of pi_human's architecture (37 -> [400, 300] ReLU -> 18, actions 0..1), as the Stage 1
    configs build it; its actor is what `training.bc.fit_actor` trains and `afo-export` exports."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC

    class _Layout(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(37,), dtype=np.float32)
        action_space = gym.spaces.Box(0.0, 1.0, shape=(18,), dtype=np.float32)

    torch.manual_seed(seed)
    return SAC("MlpPolicy", _Layout(), policy_kwargs={"net_arch": [400, 300], "activation_fn": torch.nn.ReLU},
               buffer_size=1, device="cpu", seed=seed)


def walk(env, policy, limit_s: float) -> dict:
    """The student alone from phase 0 (no support), with the eval's clock metrics over the walked part."""
    obs, _ = env.reset(seed=0)
    q, qr, ph, g = [], [], [], []
    fell = False
    for _ in range(int(round(limit_s / env.cfg.control_dt))):
        obs, _r, term, _tr, _i = env.step(policy(obs))
        if term:
            fell = True
            break
        q_ref, _ = env.reference_state(env.t)
        q.append(env.q()[env._ang])
        qr.append(q_ref[env._ang])
        ph.append(float(env.ref.phase(env.t)))
        g.append(env.grf()[0][1])
    m = walk_metrics_clock(env, np.array(q), np.array(qr), np.array(ph), np.array(g))
    return {"seconds_walked": len(q) * env.cfg.control_dt, "fell": fell,
            "joint_rmse_deg": m["joint_rmse_deg"], "grf_vertical_corr": m["grf_vertical_corr"]}


def _better(a: dict, b: dict | None) -> bool:
    if b is None:
        return True
    if a["seconds_walked"] != b["seconds_walked"]:
        return a["seconds_walked"] > b["seconds_walked"]
    ra, rb = a["joint_rmse_deg"], b["joint_rmse_deg"]
    return ra is not None and (rb is None or ra < rb)


def _summary(teacher, n, o, config, labeller, aug_s, rounds, best_round, best, t_start, c_start, rng=None,
             prior=None) -> dict:
    prior = prior or {"labels": 0, "mpc_cpu_s": 0.0}
    ml = None
    if labeller is not None:
        ml = {"weights": dataclasses.asdict(labeller.weights), "options": dataclasses.asdict(labeller.options),
              "labels": prior["labels"] + labeller.n, "cpu_s": prior["mpc_cpu_s"] + labeller.cpu_s}
    elif prior["labels"]:
        ml = {"labels": prior["labels"], "cpu_s": prior["mpc_cpu_s"]}
    return {"teacher": str(teacher), "periods": n, "options": dataclasses.asdict(o), "config": config,
            "mpc_labeller": ml, "augmented_pairs": int(n * o.aug_per_period), "augment_s": aug_s, "rounds": rounds,
            "best_round": best_round, "best": best, "wall_s": time.perf_counter() - t_start,
            "cpu_s": time.process_time() - c_start,
            "rng_state": None if rng is None else rng.bit_generator.state}


def _write(path: Path, summary: dict) -> None:
    path.write_text(json.dumps(summary, indent=1, allow_nan=True).replace("NaN", "null"))


def distill(teacher: str | Path, out: str | Path, o: DistillOptions = DistillOptions(), config: str = DEFAULT_CONFIG,
            log=print, resume: bool = False) -> dict:
    """BC + augmentation + DAgger rounds (module doc); writes OUT/round_K.zip, OUT/best.zip, OUT/summary.json and,
    after every round, OUT/data.npz (all pairs so far) with the random state in summary.json. `resume`: go on
    from the last round recorded in OUT (its pairs, actor, best and random state; `o.rounds` is the new total),
    the same rounds as a run made in one go."""
    import torch

    from training.bc import actor_policy, fit_actor

    torch.set_num_threads(1)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start, c_start = time.perf_counter(), time.process_time()
    rec = load_teacher(teacher)
    n = len(rec["u"])
    rng = np.random.default_rng(o.seed)
    env = make_env(config)
    env.reset(seed=0)
    setter = StateSetter(env)
    if rec["x0"].shape[1] != setter.nx:
        raise ValueError(f"{teacher}: x0 has {rec['x0'].shape[1]} entries, this plant's state {setter.nx}")
    obs_all = [rec["obs"].astype(np.float32)]
    lab_all = [rec["u"].astype(np.float32)]
    t0 = time.perf_counter()
    if o.aug_per_period and not (resume and (out / "data.npz").is_file()):
        oa, la = augment(rec, setter, o, rng)
        obs_all.append(oa)
        lab_all.append(la)
    aug_s = time.perf_counter() - t0
    rounds, best, best_round = [], None, -1
    first = 0
    prior = {"wall_s": 0.0, "cpu_s": 0.0, "labels": 0, "mpc_cpu_s": 0.0}
    if resume and (out / "summary.json").is_file() and (out / "data.npz").is_file():
        from stable_baselines3 import SAC

        old = json.loads((out / "summary.json").read_text())
        rounds, best, best_round = old["rounds"], old["best"], old["best_round"]
        first = len(rounds)
        z = np.load(out / "data.npz")
        obs_all, lab_all = [z["obs"]], [z["labels"]]
        rng.bit_generator.state = old["rng_state"]
        model = SAC.load(out / f"round_{first - 1}.zip", device="cpu")
        prior = {"wall_s": old["wall_s"], "cpu_s": old["cpu_s"],
                 "labels": (old.get("mpc_labeller") or {}).get("labels", 0),
                 "mpc_cpu_s": (old.get("mpc_labeller") or {}).get("cpu_s", 0.0)}
        aug_s = old["augment_s"]
        t_start -= prior["wall_s"]
        c_start -= prior["cpu_s"]
        log(f"resumed after round {first - 1} ({len(obs_all[0])} pairs)")
    else:
        model = new_actor(o.seed)
    actor = model.policy.actor
    policy = actor_policy(actor)
    labeller = None
    rep_path = Path(teacher).with_name("report.json")
    report = json.loads(rep_path.read_text()) if rep_path.is_file() else None
    for r in range(first, o.rounds + 1):
        info = {"round": r}
        if r > 0:
            t0 = time.perf_counter()
            far_n = int(round(o.mpc_after_s / env.cfg.control_dt)) if o.mpc_labels else 0
            segs = [dagger_segment(env, setter, rec, policy, None, n, o, far_n)]
            seg_n = max(1, int(round(o.segment_s / env.cfg.control_dt)))
            for s in rng.integers(0, max(1, n - 1), size=o.starts_per_round):
                segs.append(dagger_segment(env, setter, rec, policy, int(s), seg_n + far_n, o, far_n))
            for so, sl, _ in segs:
                if len(so):
                    obs_all.append(so)
                    lab_all.append(sl)
            info["dagger_pairs"] = int(sum(s[2]["labelled"] for s in segs))
            info["dagger_phase0"] = {k: v for k, v in segs[0][2].items() if k != "far"}
            info["dagger_stops"] = {k: sum(s[2]["stop"].startswith(k) for s in segs)
                                    for k in ("left the teacher", "fell", "end of record", "length")}
            far = [f for s in segs for f in s[2]["far"]]
            if o.mpc_labels and far:
                if labeller is None:
                    labeller = MpcLabeller(env, setter, rec, report, o.mpc_iterations)
                c0, n0 = labeller.cpu_s, labeller.n
                pick = rng.choice(len(far), size=min(o.mpc_labels, len(far)), replace=False)
                mo, ml = [], []
                for j in pick:
                    x, i, ob = far[int(j)]
                    try:
                        ml.append(labeller.label(x, i))
                    except FloatingPointError:
                        continue
                    mo.append(ob)
                if mo:
                    obs_all.append(np.asarray(mo, np.float32))
                    lab_all.append(np.asarray(ml, np.float32))
                info["mpc_candidates"] = len(far)
                info["mpc_labels"] = labeller.n - n0
                info["mpc_cpu_s"] = labeller.cpu_s - c0
            info["dagger_s"] = time.perf_counter() - t0
        X, Y = np.concatenate(obs_all), np.concatenate(lab_all)
        obs_all, lab_all = [X], [Y]
        t0 = time.perf_counter()
        epochs = max(o.epochs if r == 0 else max(1, o.epochs // 2),
                     -(-o.min_updates * o.batch_size // len(X)) if r == 0 else -(-o.min_updates * o.batch_size // (2 * len(X))))
        mse = fit_actor(actor, X, Y, epochs, o.batch_size, o.learning_rate, o.log_std, seed=o.seed + r)
        info["epochs"] = epochs
        info.update(pairs=int(len(X)), fit_mse=mse, fit_s=time.perf_counter() - t0)
        t0 = time.perf_counter()
        info["walk"] = walk(env, policy, o.walk_limit_s)
        info["walk_s"] = time.perf_counter() - t0
        model.save(out / f"round_{r}.zip")
        if _better(info["walk"], best):
            best, best_round = info["walk"], r
            model.save(out / "best.zip")
        info["wall_s"] = time.perf_counter() - t_start
        rounds.append(info)
        log(json.dumps(info))
        np.savez(out / "data.npz", obs=X, labels=Y)
        _write(out / "summary.json", _summary(teacher, n, o, config, labeller, aug_s, rounds, best_round, best,
                                              t_start, c_start, rng, prior))     # kept up to date: a run may stop
    summary = _summary(teacher, n, o, config, labeller, aug_s, rounds, best_round, best, t_start, c_start, rng, prior)
    _write(out / "summary.json", summary)
    return summary


def evaluate_teacher(teacher: str | Path, out: str | Path, config: str = DEFAULT_CONFIG) -> dict:
    """`afo-train eval stage1`'s own code (`training.evaluate.evaluate_stage1`: report.json, gait plots) on
    the teacher's recorded controls replayed open loop from phase 0: the plant is deterministic, so this
    reproduces the teacher's walk through the eval's env and metrics (the record must start at phase 0)."""
    import training.evaluate as ev
    from training.config import load_config

    rec = load_teacher(teacher)
    cfg = load_config(config).env
    k = {"i": 0}

    def replay(_obs):
        i = min(k["i"], len(rec["u"]) - 1)
        k["i"] += 1
        return rec["u"][i]

    keep = ev.load_policy
    ev.load_policy = lambda _p: replay
    try:
        return ev.evaluate_stage1(f"{teacher} (recorded MPC controls, replayed)", out,
                                  duration_s=len(rec["u"]) * cfg.control_dt, env_cfg=cfg)
    finally:
        ev.load_policy = keep


def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.stage1_distill", description=__doc__.split("\n")[0])
    ap.add_argument("--teacher", required=True, help="stage1_mpc teacher.npz (or a run's checkpoint.npz)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--config", default=DEFAULT_CONFIG)
    ap.add_argument("--resume", action="store_true", help="go on from the last round recorded in --out")
    ap.add_argument("--eval-teacher", action="store_true",
                    help="instead: afo-train eval stage1's report of the teacher's controls replayed (in --out)")
    for f in dataclasses.fields(DistillOptions):
        ap.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default)
    a = ap.parse_args(argv)
    if a.eval_teacher:
        r = evaluate_teacher(a.teacher, a.out, a.config)
        print(json.dumps({k: r[k] for k in ("seconds_walked", "fell", "joint_rmse_deg", "grf_vertical_corr")}))
        return 0
    o = DistillOptions(**{f.name: getattr(a, f.name) for f in dataclasses.fields(DistillOptions)})
    distill(a.teacher, a.out, o, a.config, log=lambda s: print(s, flush=True), resume=a.resume)
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
