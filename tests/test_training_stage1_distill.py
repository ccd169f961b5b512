"""training.stage1_distill: BC of the MPC teacher with local-feedback augmentation and cheap DAgger (CI-sized:
a 6-period teacher record from a short-horizon MPC run)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from training.stage1_distill import (
    DistillOptions,
    StateSetter,
    augment,
    dagger_segment,
    distill,
    feedback_label,
    load_teacher,
)
from training.stage1_mpc import MpcOptions, make_env, run


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    out = tmp_path_factory.mktemp("mpc")
    run(out, 0.03, options=MpcOptions(horizon_s=0.01, reference="original"), checkpoint_every=3, log=lambda s: None)
    return out


@pytest.fixture(scope="module")
def setter():
    env = make_env()
    env.reset(seed=0)
    return StateSetter(env)


def test_load_teacher_from_record_and_checkpoint(record, tmp_path):
    rec = load_teacher(record / "teacher.npz")
    assert rec["u"].shape == (6, 18) and rec["obs"].shape == (6, 37) and rec["K0"].shape[:2] == (6, 18)
    ck = load_teacher(record / "checkpoint.npz")             # written at period 6: the same records
    for k in rec:
        np.testing.assert_array_equal(ck[k], rec[k])
    z = dict(np.load(record / "teacher.npz"))
    del z["K0"]
    np.savez(tmp_path / "old.npz", **z)
    with pytest.raises(ValueError, match="K0"):
        load_teacher(tmp_path / "old.npz")


def test_state_setter_reproduces_recorded_observation_and_step(record, setter):
    rec = load_teacher(record / "teacher.npz")
    env = setter.env
    for i in (2, 4):
        obs = setter.set(rec["x0"][i], t=rec["t"][i], steps=i)
        np.testing.assert_array_equal(obs[:33], rec["obs"][i][:33])        # activations, angles, velocities
        env.step(rec["u"][i])
        x1 = setter.state()
        assert np.abs(x1[:setter.nq] - rec["x0"][i + 1][:setter.nq]).max() < 1e-3   # one period as the teacher's


def test_state_setter_grf_follows_the_foot_law(setter):
    # the GRF entries: the Hunt-Crossley law at the set state; a rollout's observation has the law at its
    # last physics substep (2.5 ms earlier), so they agree up to that lag (large only at a foot's landing)
    env = make_env()
    env.reset(seed=0)
    src = StateSetter(env)
    err = []
    for k in range(60):
        obs, *_ = env.step(env.ref.excitations(env.t))
        if k % 10 == 9:
            o2 = setter.set(src.state(), t=env.t, steps=env.steps)
            np.testing.assert_array_equal(o2[:33], obs[:33])
            err.append(np.abs(o2[33:] - obs[33:]).max())
    assert np.median(err) < 0.06 and max(err) > 0          # BW


def test_perturbation_keeps_the_joint_couplings(record, setter):
    rec = load_teacher(record / "teacher.npz")
    x0 = rec["x0"][3]
    o = DistillOptions()
    rng = np.random.default_rng(1)
    d = setter.perturbation(x0, rng, o)
    assert d[setter.tx_q] == 0 and d[setter.ty_q] == 0
    assert np.abs(d[setter.ang_q]).max() > np.deg2rad(0.05)
    x = x0 + d
    a = x[setter.nq + setter.nv:]
    assert np.all((a >= 0) & (a <= 1))
    # the knee translations move as the coupling polynomial says, the orthosis joint with the ankle
    for q1, q2, _v1, _v2, c, r1, r2 in setter.eq:
        def poly(v, c=c, r1=r1, r2=r2):
            s = v - r2
            return r1 + c[0] + c[1] * s + c[2] * s ** 2 + c[3] * s ** 3 + c[4] * s ** 4
        assert x[q1] - poly(x[q2]) == pytest.approx(x0[q1] - poly(x0[q2]), abs=1e-12)
        assert d[q2] != 0
    oq, aq, _ov, _av = setter.orth
    assert d[oq] == pytest.approx(d[aq])


def test_feedback_label_and_augmentation(record, setter):
    rec = load_teacher(record / "teacher.npz")
    u0, K0 = rec["u"][2], rec["K0"][2]
    d = np.zeros(setter.nx)
    np.testing.assert_allclose(feedback_label(u0, K0, d), np.clip(u0, 0, 1))
    d[setter.ang_q[2]] = 1e-3
    np.testing.assert_allclose(feedback_label(u0, K0, d), np.clip(u0 + K0.astype(float)[:, setter.ang_q[2]] * 1e-3, 0, 1))
    o = DistillOptions(aug_per_period=3)
    obs, lab = augment(rec, setter, o, np.random.default_rng(0))
    assert obs.shape == (18, 37) and lab.shape == (18, 18)
    assert np.all((lab >= 0) & (lab <= 1))
    # the same draws by hand: observation = the perturbed state's, label = the feedback law's
    rng = np.random.default_rng(0)
    for i in range(6):
        for k in range(3):
            dx = setter.perturbation(rec["x0"][i], rng, o)
            np.testing.assert_allclose(obs[3 * i + k][18:25], (rec["x0"][i] + dx)[setter.ang_q], rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(lab[3 * i + k], feedback_label(rec["u"][i], rec["K0"][i], dx), atol=1e-6)
    assert not np.allclose(lab.reshape(6, 3, 18)[:, 0], rec["u"])        # the perturbations changed the labels


def test_dagger_segment_labels_near_states_and_stops_away_from_them(record, setter):
    rec = load_teacher(record / "teacher.npz")
    env = setter.env
    o = DistillOptions()
    # replaying the teacher's own controls from its period 1 stays on its states to the end of the record
    k = {"i": 1}

    def replay(_obs):
        u = rec["u"][k["i"]]
        k["i"] += 1
        return u
    obs, _lab, info = dagger_segment(env, setter, rec, replay, 1, 100, o)
    assert info["stop"] == "end of record" and info["labelled"] == 5 and obs.shape == (5, 37)
    np.testing.assert_allclose(obs[0][:33], rec["obs"][1][:33])
    # all muscles fully on: the state leaves the teacher's neighbourhood before the record ends
    _o2, _l2, info2 = dagger_segment(env, setter, rec, lambda o_: np.ones(18), 0, 100, DistillOptions(near_act=0.05))
    assert info2["stop"] in ("left the teacher", "fell") and info2["labelled"] < 6


def test_distill_smoke_writes_rounds_and_best(record, tmp_path):
    from training.evaluate import load_policy

    o = DistillOptions(aug_per_period=2, rounds=1, starts_per_round=2, segment_s=0.01, epochs=1, min_updates=5,
                       walk_limit_s=0.05, mpc_labels=2, mpc_after_s=0.01, near=0.01, near_act=0.01)
    s = distill(record / "teacher.npz", tmp_path, o, log=lambda m: None)
    assert s["periods"] == 6 and s["augmented_pairs"] == 12 and len(s["rounds"]) == 2
    r1 = s["rounds"][1]
    assert s["rounds"][0]["pairs"] == 18 and r1["pairs"] == 18 + r1["dagger_pairs"] + r1["mpc_labels"]
    assert r1["mpc_candidates"] >= 2 and r1["mpc_labels"] == 2      # tight neighbourhood: MPC re-plans label
    assert s["mpc_labeller"]["options"]["horizon_s"] == pytest.approx(0.01)       # the record's own MPC
    assert (tmp_path / "round_0.zip").is_file() and (tmp_path / "round_1.zip").is_file()
    rep = json.loads((tmp_path / "summary.json").read_text())
    assert rep["best_round"] in (0, 1) and rep["best"]["seconds_walked"] > 0
    pol = load_policy(tmp_path / "best.zip")
    a = pol(np.zeros(37, np.float32))
    assert a.shape == (18,) and np.all((a >= 0) & (a <= 1))


def test_options_are_checked():
    with pytest.raises(ValueError, match="near"):
        DistillOptions(near=0)
    with pytest.raises(ValueError, match="rounds"):
        DistillOptions(rounds=-1)


def test_mpc_labeller_replans_from_a_recorded_state(record, setter):
    from training.stage1_distill import MpcLabeller

    rec = load_teacher(record / "teacher.npz")
    rep = json.loads((record / "report.json").read_text())
    lab = MpcLabeller(setter.env, setter, rec, rep)
    assert lab.options.horizon_s == pytest.approx(0.01) and lab.teacher.H == 2
    u = lab.label(rec["x0"][3], 3)
    # from the teacher's own state, warm-started with what it applied next: near its control there
    assert np.abs(u - rec["u"][3]).mean() < 0.15
    assert lab.n == 1 and lab.cpu_s > 0
    # it plans from the state it is given (the live plant is put there, the env clock too)
    assert setter.env.t == pytest.approx(rec["t"][3])
    x = rec["x0"][3].copy()
    x[setter.ang_q[2]] += np.deg2rad(5.0)                    # right knee 5 deg more extended
    u2 = lab.label(x, 3)
    assert np.abs(u2 - u).max() > 0.02 and np.all((u2 >= 0) & (u2 <= 1))


def test_evaluate_teacher_replays_the_record_through_the_eval(record, tmp_path):
    from training.stage1_distill import evaluate_teacher

    r = evaluate_teacher(record / "teacher.npz", tmp_path)
    run_rep = json.loads((record / "report.json").read_text())
    assert r["seconds_walked"] == pytest.approx(run_rep["seconds_walked"]) and not r["fell"]
    # the eval's env and metric on the replayed controls give the MPC run's own clock RMSE
    assert r["joint_rmse_deg"] == pytest.approx(run_rep["joint_rmse_deg"], rel=1e-9)
    assert (tmp_path / "report.json").is_file()


def test_distill_resume_equals_a_run_in_one_go(record, tmp_path):
    kw = dict(aug_per_period=2, starts_per_round=2, segment_s=0.01, epochs=1, min_updates=5, walk_limit_s=0.05,
              mpc_labels=2, mpc_after_s=0.01, near=0.01, near_act=0.01)
    one = distill(record / "teacher.npz", tmp_path / "one", DistillOptions(rounds=2, **kw), log=lambda m: None)
    distill(record / "teacher.npz", tmp_path / "two", DistillOptions(rounds=1, **kw), log=lambda m: None)
    assert (tmp_path / "two" / "data.npz").is_file()
    two = distill(record / "teacher.npz", tmp_path / "two", DistillOptions(rounds=2, **kw), log=lambda m: None,
                  resume=True)
    assert len(two["rounds"]) == 3
    for a, b in zip(one["rounds"], two["rounds"], strict=True):
        assert a["pairs"] == b["pairs"] and a["fit_mse"] == pytest.approx(b["fit_mse"], rel=1e-6)
        assert a["walk"]["seconds_walked"] == b["walk"]["seconds_walked"]
        assert a["walk"]["joint_rmse_deg"] == pytest.approx(b["walk"]["joint_rmse_deg"], rel=1e-9)
    assert two["mpc_labeller"]["labels"] == one["mpc_labeller"]["labels"] == 4
