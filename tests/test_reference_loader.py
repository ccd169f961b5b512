"""hil_sim.reference against the raw OpenSim storage files."""

from pathlib import Path

import numpy as np
import pytest

from hil_sim.reference import (
    COORDINATES,
    DEFAULT_REFERENCE_DIR,
    MUSCLES,
    PeriodicCubicSpline,
    ReferenceDataError,
    ReferenceGait,
    coordinate_values,
    heel_strikes,
    read_storage,
)

pytestmark = pytest.mark.skipif(not DEFAULT_REFERENCE_DIR.is_dir(), reason="shared reference data missing")


@pytest.fixture(scope="module")
def ref():
    return ReferenceGait()


def _raw_row(path: Path, row: int) -> tuple[list[str], list[float]]:
    lines = path.read_text().splitlines()
    end = next(i for i, ln in enumerate(lines) if ln.strip() == "endheader")
    names = lines[end + 1].split("\t")
    return [n.strip() for n in names], [float(x) for x in lines[end + 2 + row].split()]


def test_storage_matches_raw_text_and_degrees_flag():
    p = DEFAULT_REFERENCE_DIR / "subject01_walk_IK.mot"
    st = read_storage(p)
    names, row = _raw_row(p, 5)
    assert st.in_degrees
    assert st.time[5] == pytest.approx(row[0])
    assert st.column("knee_angle_r")[5] == pytest.approx(row[names.index("knee_angle_r")])
    si = coordinate_values(st)
    assert si[5, COORDINATES.index("knee_angle_r")] == pytest.approx(np.deg2rad(row[names.index("knee_angle_r")]))
    assert si[5, COORDINATES.index("pelvis_ty")] == pytest.approx(row[names.index("pelvis_ty")])   # metres kept
    ctrl = read_storage(DEFAULT_REFERENCE_DIR / "walk_subject_controls.sto")
    assert not ctrl.in_degrees and all(m in ctrl.columns for m in MUSCLES)


def test_bad_files_give_clear_errors(tmp_path):
    with pytest.raises(ReferenceDataError, match="not found"):
        read_storage(tmp_path / "nope.sto")
    bad = tmp_path / "bad.sto"
    bad.write_text("header\nversion=1\ntime\tx\n0\t1\n")
    with pytest.raises(ReferenceDataError, match="endheader"):
        read_storage(bad)
    with pytest.raises(ReferenceDataError, match="no column"):
        read_storage(DEFAULT_REFERENCE_DIR / "subject01_walk_IK.mot").column("lumbar_bending")


def test_cycle_is_right_heel_strike_to_right_heel_strike(ref):
    grf = read_storage(DEFAULT_REFERENCE_DIR / "subject01_walk_grf.mot")
    fy = grf.column("ground_force_vy")
    # just before the detected strike the right foot is unloaded, just after it carries load
    for ts in (ref.t_start, ref.t_end):
        assert np.interp(ts - 0.02, grf.time, fy) < 20.0 < np.interp(ts + 0.02, grf.time, fy)
    assert 1.0 < ref.period < 1.4
    assert ref.duration == pytest.approx(3 * ref.period)
    # the left heel strikes about half a cycle later
    left = heel_strikes(grf.time, grf.column("1_ground_force_vy"))
    mid = left[(left > ref.t_start) & (left < ref.t_end)]
    assert mid.size == 1 and 0.4 < (mid[0] - ref.t_start) / ref.period < 0.6


def test_reference_follows_cmc_kinematics_and_speeds(ref):
    q = read_storage(DEFAULT_REFERENCE_DIR / "walk_subject_Kinematics_q.sto")
    u = read_storage(DEFAULT_REFERENCE_DIR / "walk_subject_Kinematics_u.sto")
    qv, uv = coordinate_values(q), coordinate_values(u)
    ts = np.linspace(ref.t_start + 0.1, ref.t_end - 0.1, 40)
    for name in ("hip_flexion_r", "knee_angle_r", "ankle_angle_r", "knee_angle_l"):
        j = COORDINATES.index(name)
        raw = np.interp(ts, q.time, qv[:, j])
        ours = np.array([ref.q(t - ref.t_start)[j] for t in ts])
        assert np.max(np.abs(raw - ours)) < np.deg2rad(1.5), name
        raw_u = np.interp(ts, u.time, uv[:, j])
        ours_u = np.array([ref.qd(t - ref.t_start)[j] for t in ts])
        assert np.sqrt(np.mean((raw_u - ours_u) ** 2)) < 0.1, name          # rad/s


def test_periodic_and_smooth_across_cycles(ref):
    eps = 1e-6
    for t in (ref.period, 2 * ref.period):
        a, b = ref.at(t - eps), ref.at(t + eps)
        j = [COORDINATES.index(n) for n in COORDINATES if n != "pelvis_tx"]
        assert np.allclose(a.q[j], b.q[j], atol=1e-4)
        assert np.allclose(a.qd[j], b.qd[j], atol=1e-3)
    # pelvis_tx advances by the mean (treadmill) drift per cycle
    tx = COORDINATES.index("pelvis_tx")
    assert ref.q(ref.period)[tx] - ref.q(0.0)[tx] == pytest.approx(ref.mean_speed * ref.period, abs=1e-9)


def test_phase_lookup_and_excitations(ref):
    assert ref.phase(0.25 * ref.period) == pytest.approx(0.25)
    assert ref.phase(7.25 * ref.period) == pytest.approx(0.25)
    assert ref.phase(-0.25 * ref.period) == pytest.approx(0.75)
    s = ref.at_phase(0.3, cycle=2)
    assert s.time == pytest.approx(2.3 * ref.period)
    keep = [i for i, n in enumerate(COORDINATES) if n != "pelvis_tx"]
    assert np.allclose(s.q[keep], ref.at_phase(0.3).q[keep])
    assert s.excitations.shape == (18,) and np.all((s.excitations >= 0) & (s.excitations <= 1))
    # measured GRF: at heel strike the right vertical load is small, in mid stance about body weight
    assert ref.at_phase(0.0).grf_r[1] < 100.0
    assert 0.7 * ref.body_weight_n < ref.at_phase(0.25).grf_r[1] < 1.3 * ref.body_weight_n
    assert 650 < ref.body_weight_n < 800
    with pytest.raises(ValueError):
        ref.at_phase(float("nan"))


def test_periodic_spline_reproduces_a_sine():
    period = 2.0
    t = np.linspace(0, period, 40, endpoint=False)
    sp = PeriodicCubicSpline(t, np.sin(2 * np.pi * t / period), period)
    tt = np.linspace(-3, 5, 97)
    w = 2 * np.pi / period
    assert np.max(np.abs(sp(tt)[:, 0] - np.sin(w * tt))) < 1e-4
    assert np.max(np.abs(sp(tt, 1)[:, 0] - w * np.cos(w * tt))) < 1e-3
    assert np.max(np.abs(sp(tt, 2)[:, 0] + w * w * np.sin(w * tt))) < 5e-2
    # passes through its knots
    assert np.allclose(sp(t)[:, 0], np.sin(w * t))
