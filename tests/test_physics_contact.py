"""Hunt-Crossley foot contact against hand computations of OpenSim/Simbody's law."""

import math

import numpy as np
import pytest

from hil_sim.contact import HuntCrossleyParams, contact_points, hertz_depth_for_load, hunt_crossley_forces

P = HuntCrossleyParams()


def hand(depth, radius, v, p=P):
    """Scalar transcription of Simbody's HuntCrossleyForceImpl::calcForce for sphere vs half-space."""
    s1 = p.stiffness ** (2 / 3)            # each surface stores k^(2/3)
    k = s1 * 0.5                            # param1.stiffness * s1 with s1 = 1/2 for equal surfaces
    fh = 4 / 3 * k * depth * math.sqrt(radius * k * depth)
    vn = -v[2]
    f = max(0.0, fh * (1 + 1.5 * p.dissipation * vn))
    vt = np.array([v[0], v[1], 0.0])
    vs = np.linalg.norm(vt)
    out = np.array([0.0, 0.0, f])
    if vs > 0:
        vrel = vs / p.transition_velocity
        ff = f * (min(vrel, 1) * (p.dynamic_friction + 2 * (p.static_friction - p.dynamic_friction) / (1 + vrel**2))
                  + p.viscous_friction * vs)
        out -= ff * vt / vs
    return out


@pytest.mark.parametrize("depth,radius,v", [
    (0.01, 0.035, (0.0, 0.0, 0.0)),
    (0.005, 0.025, (0.05, 0.0, -0.3)),       # approaching, slow slip (static regime)
    (0.012, 0.02, (-0.8, 0.0, 0.1)),          # separating, fast slip
    (0.002, 0.035, (0.0, 0.0, 2.0)),          # separating faster than the dissipation allows: f = 0
])
def test_force_matches_hand_computation(depth, radius, v):
    got = hunt_crossley_forces(np.array([depth]), np.array([radius]), np.array([v], dtype=float), P)[0]
    assert got == pytest.approx(hand(depth, radius, v), rel=1e-12, abs=1e-9)


def test_numbers_for_one_case_by_hand():
    # k^(2/3) of 3067776 = 21111.9 (approx), k' = 10555.9; x = 0.01, R = 0.035:
    # fH = 4/3 * 10555.9 * 0.01 * sqrt(0.035 * 10555.9 * 0.01) = 140.75 * 1.9221 = 270.5 N
    f = hunt_crossley_forces(np.array([0.01]), np.array([0.035]), np.zeros((1, 3)), P)[0]
    assert f[2] == pytest.approx(270.5, rel=2e-3)
    assert f[0] == f[1] == 0.0


def test_no_force_without_penetration_and_vectorised_rows_are_independent():
    depth, pts = contact_points(np.array([[0.0, 0, 0.04], [1.0, 0, 0.03], [2.0, 0, 0.02]]), np.array([0.035, 0.035, 0.035]))
    assert depth == pytest.approx([-0.005, 0.005, 0.015])
    assert pts[1, 2] == pytest.approx(-0.0025)     # middle of the overlap
    v = np.array([[0.1, 0, -0.1], [0.3, 0, 0.0], [0.0, 0, -0.05]])
    f = hunt_crossley_forces(depth, np.full(3, 0.035), v, P)
    assert np.all(f[0] == 0.0)
    for i in (1, 2):
        assert f[i] == pytest.approx(hand(depth[i], 0.035, v[i]))


def test_friction_never_exceeds_the_coefficients_and_opposes_slip():
    speeds = np.linspace(1e-4, 3.0, 200)
    v = np.column_stack([speeds, np.zeros_like(speeds), np.zeros_like(speeds)])
    f = hunt_crossley_forces(np.full(200, 0.01), np.full(200, 0.03), v, P)
    mu = -f[:, 0] / f[:, 2]
    assert np.all(mu > 0)
    assert np.all(mu <= P.static_friction + 2 * (P.static_friction - P.dynamic_friction) + P.viscous_friction * speeds + 1e-12)
    # at and above the transition velocity the Coulomb part is dynamic friction (+ viscous)
    above = speeds >= P.transition_velocity
    vrel = speeds[above] / P.transition_velocity
    assert mu[above] == pytest.approx(P.dynamic_friction + 2 * (P.static_friction - P.dynamic_friction) / (1 + vrel**2)
                                      + P.viscous_friction * speeds[above])


def test_static_depth_inverts_the_hertz_law():
    x = hertz_depth_for_load(120.0, 0.03, P)
    f = hunt_crossley_forces(np.array([x]), np.array([0.03]), np.zeros((1, 3)), P)[0, 2]
    assert f == pytest.approx(120.0, rel=1e-9)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="stiffness"):
        HuntCrossleyParams(stiffness=0.0)
    with pytest.raises(ValueError, match="dissipation"):
        HuntCrossleyParams(dissipation=-1.0)


def test_scalar_fast_path_equals_the_vectorised_law():
    from hil_sim.contact import hunt_crossley_scalar

    rng = np.random.default_rng(0)
    depth = rng.uniform(-0.005, 0.02, 300)
    radii = rng.uniform(0.015, 0.04, 300)
    v = rng.normal(0.0, 0.5, (300, 3))
    for cap in (None, 3000.0):
        vec = hunt_crossley_forces(depth, radii, v, P, max_damping=cap)
        for i in range(300):
            sc = hunt_crossley_scalar(depth[i], radii[i], *v[i], P.effective_stiffness, P.dissipation,
                                      P.static_friction, P.dynamic_friction, P.viscous_friction,
                                      P.transition_velocity, math.inf if cap is None else cap)
            assert sc == pytest.approx(vec[i], rel=1e-12, abs=1e-9)


def test_damping_guard_only_acts_on_large_forces():
    v = np.array([[0.3, 0.0, -0.5]])
    small = hunt_crossley_forces(np.array([0.005]), np.array([0.03]), v, P, max_damping=4000.0)
    assert small == pytest.approx(hunt_crossley_forces(np.array([0.005]), np.array([0.03]), v, P))
    big = hunt_crossley_forces(np.array([0.04]), np.array([0.03]), v, P, max_damping=4000.0)
    exact = hunt_crossley_forces(np.array([0.04]), np.array([0.03]), v, P)
    assert big[0, 2] < exact[0, 2]
