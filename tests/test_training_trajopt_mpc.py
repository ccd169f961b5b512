"""training.stage1_mpc: the receding-horizon iLQR teacher on the real Stage 1 plant (short horizons, CI-sized)."""

from __future__ import annotations

import numpy as np
import pytest

from training.stage1_mpc import MpcOptions, MpcTeacher, MpcWeights, make_env, walk_metrics_clock


def test_weights_spec_parses_and_rejects():
    w = MpcWeights.from_spec("angle_deg=3; grf_bw=0.2")
    assert w.angle_deg == 3.0 and w.grf_bw == 0.2 and w.pelvis_ty_m == MpcWeights().pelvis_ty_m
    with pytest.raises(ValueError, match="field"):
        MpcWeights.from_spec("nope=1")
    with pytest.raises(ValueError, match="> 0"):
        MpcWeights.from_spec("angle_deg=0")
    with pytest.raises(ValueError, match="fitted"):
        MpcTeacher(make_env(), options=MpcOptions(reference="other"))


def _walk(env, act, periods):
    env.reset(seed=0)
    q, qr, ph, g = [], [], [], []
    for _ in range(periods):
        u = act()
        assert u.shape == (18,) and np.all(u >= 0.0) and np.all(u <= 1.0)
        _o, _r, term, _t, _i = env.step(u)
        assert not term
        q_ref, _ = env.reference_state(env.t)
        q.append(env.q()[env._ang])
        qr.append(q_ref[env._ang])
        ph.append(float(env.ref.phase(env.t)))
        g.append(env.grf()[0][1])
    return walk_metrics_clock(env, np.array(q), np.array(qr), np.array(ph), np.array(g))


def test_mpc_plans_from_the_live_state_and_tracks_better_than_open_loop():
    env = make_env()
    teacher = MpcTeacher(env, options=MpcOptions(horizon_s=0.03, iterations=1, reference="original"))
    env.reset(seed=0)
    qpos0 = env.data.qpos.copy()
    steps0 = env.plant._steps
    u = teacher.act()
    np.testing.assert_array_equal(env.data.qpos, qpos0)          # planning leaves the live state as it was
    assert env.plant._steps == steps0
    assert teacher.last.costs[-1] <= teacher.last.costs[0]       # the iteration did not make the plan worse
    assert teacher.U.shape == (teacher.H, 18)
    np.testing.assert_array_equal(teacher.U[:-1], teacher.last.U[1:])   # warm start = shifted solution
    assert np.all((u >= 0) & (u <= 1))
    # 0.15 s from phase 0: the MPC's clock RMSE beats the reference CMC excitations applied open loop
    periods = 30
    teacher = MpcTeacher(env, options=MpcOptions(horizon_s=0.03, iterations=1, reference="original"))
    mpc = _walk(env, teacher.act, periods)
    open_loop = _walk(env, lambda: env.ref.excitations(env.t), periods)
    assert mpc["joint_rmse_deg"] < 0.8 * open_loop["joint_rmse_deg"]


def test_mpc_refresh_reuses_shifted_linearisations():
    env = make_env()
    env.reset(seed=0)
    teacher = MpcTeacher(env, options=MpcOptions(horizon_s=0.03, refresh=3, reference="original"))
    n0 = teacher.dyn.n_steps
    teacher.act()
    first = teacher.dyn.n_steps - n0                 # every stage linearised on the first period
    env.step(teacher.U[0])
    n1 = teacher.dyn.n_steps
    teacher.act()
    second = teacher.dyn.n_steps - n1
    assert second < 0.7 * first
    assert len(teacher._lin) == teacher.H


def test_options_reject_iterations_with_refresh():
    with pytest.raises(ValueError, match="iterations 1 or refresh 1"):
        MpcOptions(refresh=3, iterations=2)
    with pytest.raises(ValueError, match=">= 1"):
        MpcOptions(iterations=0)
    MpcOptions(refresh=3, iterations=1)


def test_run_reports_cpu_and_resumes_from_its_checkpoint(tmp_path):
    import json

    from training.stage1_mpc import run

    opts = MpcOptions(horizon_s=0.01, reference="original")
    first = run(tmp_path, 0.01, options=opts, checkpoint_every=1, log=lambda s: None)
    assert first["periods"] == 2 and first["seconds_walked"] == pytest.approx(0.01)
    assert 0 < first["cpu_s_per_period"] and first["cpu_s"] == pytest.approx(2 * first["cpu_s_per_period"])
    ck = tmp_path / "checkpoint.npz"
    z = dict(np.load(ck))
    assert float(z["cpu"]) > 0
    z["cpu"] = np.float64(1000.0)                          # marks the CPU the checkpoint carries
    np.savez(ck, **z)
    again = run(tmp_path, 0.02, options=opts, checkpoint_every=1, log=lambda s: None)
    assert again["periods"] == 4                           # the two recorded periods are kept, two more added
    assert again["cpu_s"] > 1000.0                         # CPU carried over from the checkpoint
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["periods"] == 4 and rep["seconds_walked"] == pytest.approx(0.02)
    # a resumed walk continues the same one: it matches a walk made in one go
    one = run(tmp_path / "one", 0.02, options=opts, checkpoint_every=0, log=lambda s: None)
    assert one["joint_rmse_deg"] == pytest.approx(again["joint_rmse_deg"], rel=1e-6)


def test_run_records_plan_start_state_and_first_stage_gain(tmp_path):
    from training.stage1_mpc import run

    opts = MpcOptions(horizon_s=0.01, reference="original")
    run(tmp_path, 0.01, options=opts, checkpoint_every=1, log=lambda s: None)
    z = np.load(tmp_path / "teacher.npz")
    env = make_env()
    env.reset(seed=0)
    nx = env.model.nq + env.model.nv + 18
    assert z["x0"].shape == (2, nx) and z["K0"].shape == (2, 18, nx) and z["K0"].dtype == np.float32
    # the first plan starts from the reset state; the checkpoint carries the same records
    x_reset = np.concatenate([env.data.qpos, env.data.qvel, env.data.act[env.muscle_ids]])
    np.testing.assert_array_equal(z["x0"][0], x_reset)
    assert not np.array_equal(z["x0"][1], z["x0"][0])
    ck = np.load(tmp_path / "checkpoint.npz")
    np.testing.assert_array_equal(ck["rec_K0"], z["K0"])
    np.testing.assert_array_equal(ck["rec_x0"], z["x0"])
    assert np.abs(z["K0"]).max() > 0


def test_first_stage_gain_predicts_the_replanned_control():
    import mujoco

    env = make_env()
    env.reset(seed=0)
    # a (nearly) converged plan, so that a one-iteration re-plan from it is a local correction
    ta = MpcTeacher(env, options=MpcOptions(horizon_s=0.03, iterations=10, reference="original"))
    ta.act()
    x0, K0 = ta.last_x0, ta.last_K0
    np.testing.assert_array_equal(K0, ta.last.K[0].astype(np.float32))
    np.testing.assert_array_equal(x0, np.concatenate([env.data.qpos, env.data.qvel, env.data.act[env.muscle_ids]]))
    U_conv = ta.last.U.copy()
    nq, nv = env.model.nq, env.model.nv

    def replan(d):
        env.reset(seed=0)
        env.data.qpos[:] += d[:nq]
        env.data.qvel[:] += d[nq:nq + nv]
        env.data.act[env.muscle_ids] += d[nq + nv:]
        mujoco.mj_forward(env.model, env.data)
        tb = MpcTeacher(env, options=MpcOptions(horizon_s=0.03, iterations=1, reference="original"))
        tb.U = U_conv.copy()
        return tb.act()

    base = replan(np.zeros_like(x0))
    rng = np.random.default_rng(0)
    cos = []
    for _ in range(4):
        d = np.zeros_like(x0)
        d[:nq] = 5e-4 * rng.standard_normal(nq)            # ~0.03 deg / 0.5 mm
        d[nq:nq + nv] = 1e-2 * rng.standard_normal(nv)     # ~0.6 deg/s
        du = replan(d) - base
        pred = K0.astype(float) @ d
        cos.append(du @ pred / (np.linalg.norm(du) * np.linalg.norm(pred)))
    # the re-plan's change points where u0 + K0 d says (FD Jacobians through contact: not exactly;
    # an unrelated gain gives cosines ~0)
    assert np.mean(cos) > 0.6 and min(cos) > 0.3, cos
