"""The EFM law itself: contact, normal direction, scaling, dissipation, Stribeck friction, energy, backends."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil_sim.cuff_mesh import CuffSpec, load_cuff_mesh, shank_sphere_centers
from hil_sim.efm import (
    EFM_PARAM_KEYS,
    TABLE_I_EFM,
    EfmMesh,
    EfmParams,
    compiled_kernel_available,
    elastic_foundation_force,
    face_geometry,
    shift_torque,
)

P = TABLE_I_EFM
PARAMS = {k: getattr(P, k) for k in EFM_PARAM_KEYS}


def box(half=(0.03, 0.03, 0.03)):
    """Closed box, 12 outward counter-clockwise triangles."""
    hx, hy, hz = half
    v = np.array([[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return v, np.array(f)


def top_spring(v, f):
    """Centroid, normal and area of the +z face whose centroid has x > 0."""
    cen, nrm, area = face_geometry(v, f)
    k = int(np.flatnonzero((nrm[:, 2] > 0.99) & (cen[:, 0] > 0))[0])
    return cen[k], nrm[k], area[k]


def over_spring(cen, nrm, radius, depth):
    """Sphere centre on the face normal through the centroid, `depth` m of compression."""
    return cen + (radius - depth) * nrm


CUFF = load_cuff_mesh()
SPEC = CuffSpec()


@pytest.fixture(scope="module", params=["pure", "numpy", "c"])
def force_fn(request):
    """The three implementations, as force(v, f, c, r, vel, w=None)."""
    if request.param == "pure":
        return lambda v, f, c, r, vel, w=None, p=PARAMS: elastic_foundation_force(v, f, c, r, vel, p, w)
    if request.param == "c" and not compiled_kernel_available():
        pytest.skip("no C compiler here: the numpy backend is the one in use")
    backend = request.param

    def fn(v, f, c, r, vel, w=None, p=PARAMS):
        return EfmMesh(v, f, p, backend=backend).force(c, r, vel, w)

    return fn


def test_zero_when_not_touching(force_fn):
    v, f = CUFF
    centres = shank_sphere_centers(SPEC, 0.05, preload=-0.0002)  # 0.2 mm short of the wall
    for c in centres:
        assert np.array_equal(force_fn(v, f, c, 0.05, [0.3, -0.2, 0.1]), np.zeros(3))
    assert np.array_equal(force_fn(v, f, [0.0, 0.0, 0.0], 0.05, [0.0, 0.0, 0.0]), np.zeros(3))
    assert np.array_equal(force_fn(v, f, [0.5, 0.5, 0.5], 0.05, [0.0, 0.0, 0.0]), np.zeros(3))


def test_pure_penetration_pushes_along_face_normal(force_fn):
    v, f = box()
    cen, nrm, area = top_spring(v, f)
    r, d = 0.02, 0.001
    force = force_fn(v, f, over_spring(cen, nrm, r, d), r, [0.0, 0.0, 0.0])
    np.testing.assert_allclose(force, P.stiffness * area * d * nrm, rtol=1e-12, atol=1e-9)


def test_cuff_centre_penetration_is_along_cuff_normal(force_fn):
    v, f = CUFF
    c = shank_sphere_centers(SPEC, 0.05, preload=0.0015)[0]
    c[1] = 0.0  # on the mirror planes of the mesh
    force = force_fn(v, f, c, 0.05, [0.0, 0.0, 0.0])
    assert force[0] < -100.0  # pushes the shank sphere toward the axis (-x of the cuff frame)
    assert abs(force[1]) < 1e-9 * abs(force[0]) and abs(force[2]) < 1e-9 * abs(force[0])


def test_magnitude_linear_in_depth_area_and_stiffness(force_fn):
    v, f = box()
    cen, nrm, area = top_spring(v, f)
    r = 0.02
    f1 = force_fn(v, f, over_spring(cen, nrm, r, 0.0005), r, [0, 0, 0])[2]
    f2 = force_fn(v, f, over_spring(cen, nrm, r, 0.0015), r, [0, 0, 0])[2]
    assert f2 / f1 == pytest.approx(3.0, rel=1e-12)
    vb, fb = box((0.06, 0.06, 0.03))  # 4x the face area, same height
    cenb, nrmb, areab = top_spring(vb, fb)
    assert areab / area == pytest.approx(4.0, rel=1e-12)
    fb1 = force_fn(vb, fb, over_spring(cenb, nrmb, r, 0.0005), r, [0, 0, 0])[2]
    assert fb1 / f1 == pytest.approx(4.0, rel=1e-12)
    soft = dict(PARAMS, stiffness=P.stiffness / 10.0)
    fs = force_fn(v, f, over_spring(cen, nrm, r, 0.0005), r, [0, 0, 0], p=soft)[2]
    assert fs / f1 == pytest.approx(0.1, rel=1e-12)


@pytest.mark.parametrize("vn", [0.01, 0.05, 0.15, -0.01, -0.1, -0.19])
def test_dissipation_resists_approach_and_release(force_fn, vn):
    v, f = box()
    cen, nrm, area = top_spring(v, f)
    r, d = 0.02, 0.001
    c = over_spring(cen, nrm, r, d)
    static = force_fn(v, f, c, r, [0, 0, 0])[2]
    moving = force_fn(v, f, c, r, -vn * nrm)[2]  # vn > 0: the sphere moves into the face
    assert moving == pytest.approx(static * (1.0 + P.dissipation * vn), rel=1e-12)
    assert (moving > static) == (vn > 0)


def test_fast_release_drops_the_spring(force_fn):
    v, f = box()
    cen, nrm, _ = top_spring(v, f)
    c = over_spring(cen, nrm, 0.02, 0.001)
    vn = -1.0 / P.dissipation - 0.01  # receding faster than 1/c_d: the law would pull; it gives 0 instead
    assert np.array_equal(force_fn(v, f, c, 0.02, -vn * nrm + [0.1, 0, 0]), np.zeros(3))


def stribeck(slip: float, p: EfmParams = P) -> float:
    x = slip / p.transition_velocity
    return min(x, 1.0) * (p.dynamic_friction + 2 * (p.static_friction - p.dynamic_friction) / (1 + x * x)) + (
        p.viscous_friction * slip
    )


@pytest.mark.parametrize("slip", [0.001, 0.05, 0.15, 0.2, 0.25, 0.6, 2.0, 10.0])
def test_friction_opposes_sliding_with_stribeck_coefficient(force_fn, slip):
    v, f = box()
    cen, nrm, area = top_spring(v, f)
    r, d = 0.02, 0.001
    direction = np.array([0.6, -0.8, 0.0])
    force = force_fn(v, f, over_spring(cen, nrm, r, d), r, slip * direction)
    normal = P.stiffness * area * d
    assert force[2] == pytest.approx(normal, rel=1e-12)
    tangential = force[:2]
    assert np.dot(tangential, direction[:2]) < 0.0  # opposes the slip
    np.testing.assert_allclose(np.cross(np.r_[tangential, 0.0], direction), 0.0, atol=1e-9 * normal)
    assert np.linalg.norm(tangential) / normal == pytest.approx(stribeck(slip), rel=1e-12)


def test_stribeck_peak_is_static_friction_at_transition_then_decays_to_dynamic():
    assert stribeck(P.transition_velocity) == pytest.approx(P.static_friction + P.viscous_friction * 0.2)
    no_visc = EfmParams(viscous_friction=0.0)
    speeds = np.linspace(0.001, 5.0, 500)
    mu = np.array([stribeck(s, no_visc) for s in speeds])
    peak = speeds[np.argmax(mu)]
    assert abs(peak - no_visc.transition_velocity) < 0.011
    assert mu.max() <= no_visc.static_friction + 1e-12
    assert stribeck(no_visc.transition_velocity, no_visc) == pytest.approx(no_visc.static_friction, rel=1e-12)
    after = mu[speeds > no_visc.transition_velocity]
    assert np.all(np.diff(after) < 0) and after[-1] == pytest.approx(no_visc.dynamic_friction, abs=0.005)
    # The implementation follows the same curve (checked through the box face, numpy backend).
    v, f = box()
    cen, nrm, area = top_spring(v, f)
    mesh = EfmMesh(v, f, no_visc, backend="numpy")
    c = over_spring(cen, nrm, 0.02, 0.001)
    for s in (0.05, 0.2, 1.0, 5.0):
        force = mesh.force(c, 0.02, [s, 0.0, 0.0])
        assert -force[0] / force[2] == pytest.approx(stribeck(s, no_visc), rel=1e-12)


def test_force_is_minus_gradient_of_potential_energy():
    """With no velocity the EFM is conservative: F = -dE/dc (central differences on the cuff)."""
    v, f = CUFF
    mesh = EfmMesh(v, f, backend="numpy")
    c0 = shank_sphere_centers(SPEC, 0.05, preload=0.002)[0] + [0.0, 0.003, 0.004]
    zero = np.zeros((1, 3))
    force = mesh.contact(c0[None], 0.05, zero).force[0]
    h = 1e-7
    grad = np.zeros(3)
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        ep = mesh.contact((c0 + e)[None], 0.05, zero).potential_energy[0]
        em = mesh.contact((c0 - e)[None], 0.05, zero).potential_energy[0]
        grad[i] = (ep - em) / (2 * h)
    np.testing.assert_allclose(force, -grad, rtol=1e-5, atol=1e-4)


def test_torque_transfers_between_reference_points_and_point_on_surface():
    v, f = CUFF
    mesh = EfmMesh(v, f)
    centres = shank_sphere_centers(SPEC, 0.05, preload=0.0015)
    vel = np.array([[0.02, 0.15, -0.05], [-0.01, 0.3, 0.1]])
    omega = np.array([[1.0, -2.0, 0.5], [0.0, 3.0, 0.0]])
    p1 = np.array([0.01, 0.2, -0.03])
    p2 = np.array([-0.05, -0.1, 0.02])
    a = mesh.contact(centres, [0.05, 0.05], vel, omega, p1)
    b = mesh.contact(centres, [0.05, 0.05], vel, omega, p2)
    np.testing.assert_allclose(b.torque, shift_torque(a.torque, a.force, p1, p2), rtol=1e-10, atol=1e-10)
    assert np.all(a.n_springs > 0)
    dist = np.linalg.norm(a.point - centres, axis=1)
    assert np.all(dist <= 0.05 + 1e-12) and np.all(dist > 0.045)  # inside the sphere, near its surface
    assert np.all(a.point[:, 0] > centres[:, 0] + 0.045)  # on the side facing the cuff wall (+x)
    np.testing.assert_allclose(a.total_force, a.force.sum(axis=0))
    still = mesh.contact(centres, [0.05, 0.05], np.zeros((2, 3)))
    np.testing.assert_allclose(still.torque, 0.0, atol=1e-9)  # radial springs: no moment about the centre


def test_backends_and_pure_function_agree_on_random_states():
    v, f = CUFF
    rng = np.random.default_rng(3)
    meshes = [EfmMesh(v, f, backend="numpy")]
    if compiled_kernel_available():
        meshes.append(EfmMesh(v, f, backend="c"))
    for _ in range(60):
        n = int(rng.integers(1, 4))
        theta = rng.uniform(-1.2, 1.2, n)
        e = SPEC.inner_radius - 0.05 + rng.uniform(-0.001, 0.004, n)
        c = np.stack([e * np.cos(theta), rng.uniform(-0.07, 0.07, n), e * np.sin(theta)], axis=1)
        vel, omega = rng.normal(0, 0.3, (n, 3)), rng.normal(0, 3.0, (n, 3))
        ref = rng.normal(0, 0.1, 3)
        results = [m.contact(c, 0.05, vel, omega, ref) for m in meshes]
        for s in range(n):
            pure = elastic_foundation_force(v, f, c[s], 0.05, vel[s], PARAMS, omega[s])
            for res in results:
                np.testing.assert_allclose(res.force[s], pure, rtol=1e-11, atol=1e-9)
        for res in results[1:]:
            for name in ("torque", "point", "potential_energy"):
                np.testing.assert_allclose(getattr(res, name), getattr(results[0], name), rtol=1e-11, atol=1e-11)
            np.testing.assert_array_equal(res.n_springs, results[0].n_springs)


def test_params_are_validated_with_clear_errors():
    with pytest.raises(KeyError, match="missing.*stiffness"):
        EfmParams.from_mapping({k: 1.0 for k in EFM_PARAM_KEYS if k != "stiffness"})
    with pytest.raises(KeyError, match="unknown.*stifness"):
        EfmParams.from_mapping(dict(PARAMS, stifness=1.0))
    with pytest.raises(ValueError, match="transition_velocity"):
        EfmParams.from_mapping(dict(PARAMS, transition_velocity=0.0))
    with pytest.raises(ValueError, match="dissipation"):
        EfmParams(dissipation=-1.0)
    with pytest.raises(ValueError, match="numbers"):
        EfmParams.from_mapping(dict(PARAMS, stiffness="stiff"))
    assert EfmParams.from_mapping(PARAMS) == TABLE_I_EFM
    assert TABLE_I_EFM.as_array().tolist() == [1e9, 5.0, 0.7, 0.5, 0.3, 0.2]


def test_bad_geometry_and_state_are_rejected():
    v, f = box()
    with pytest.raises(ValueError, match="0-based"):
        elastic_foundation_force(v, f + 1, [0, 0, 0], 0.01, [0, 0, 0], PARAMS)
    with pytest.raises(ValueError, match="vertices must have shape"):
        elastic_foundation_force(v[:, :2], f, [0, 0, 0], 0.01, [0, 0, 0], PARAMS)
    with pytest.raises(ValueError, match="zero-area"):
        elastic_foundation_force(v, np.vstack([f, [0, 0, 1]]), [0, 0, 0], 0.01, [0, 0, 0], PARAMS)
    with pytest.raises(ValueError, match="sphere_center"):
        elastic_foundation_force(v, f, [0, math.nan, 0], 0.01, [0, 0, 0], PARAMS)
    with pytest.raises(ValueError, match="sphere_radius"):
        elastic_foundation_force(v, f, [0, 0, 0], -0.01, [0, 0, 0], PARAMS)
    mesh = EfmMesh(v, f)
    with pytest.raises(ValueError, match="sphere 0: inputs must be finite"):
        mesh.contact([[0, 0, 0]], 0.01, [[0, math.inf, 0]])
    with pytest.raises(ValueError, match="centers"):
        mesh.contact([[0, 0, 0], [0, 0, 0]], 0.01, [[0, 0, 0], [0, 0, 0], [0, 0, 0]])
    with pytest.raises(ValueError, match="radius > 0"):
        mesh.contact([[0, 0, 0]], 0.0, [[0, 0, 0]])
    with pytest.raises(ValueError, match="backend"):
        EfmMesh(v, f, backend="fortran")


def test_without_a_compiler_the_numpy_path_takes_over(tmp_path):
    """Fresh cache + a failing compiler: 'auto' warns and runs numpy, 'c' refuses with a clear error."""
    import os
    import subprocess
    import sys

    code = (
        "import warnings, numpy as np\n"
        "from hil_sim.efm import EfmMesh\n"
        "from hil_sim.cuff_mesh import load_cuff_mesh, shank_sphere_centers, CuffSpec\n"
        "v, f = load_cuff_mesh()\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    m = EfmMesh(v, f)\n"
        "assert m.backend == 'numpy' and any('numpy path' in str(x.message) for x in w), m.backend\n"
        "c = shank_sphere_centers(CuffSpec(), 0.05, 0.001)\n"
        "assert m.contact(c, 0.05, np.zeros((2, 3))).force[0, 0] < -50\n"
        "try:\n"
        "    EfmMesh(v, f, backend='c')\n"
        "except RuntimeError as e:\n"
        "    assert 'C compiler' in str(e)\n"
        "else:\n"
        "    raise AssertionError('backend c without a compiler must raise')\n"
    )
    env = dict(os.environ, AFO_EFM_CACHE=str(tmp_path), CC="/bin/false")
    env.pop("AFO_EFM_BACKEND", None)
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


@pytest.mark.parametrize("backend", ["numpy", "c"])
def test_batch_views_are_the_allocation_free_path(backend):
    if backend == "c" and not compiled_kernel_available():
        pytest.skip("no C compiler here")
    v, f = CUFF
    mesh = EfmMesh(v, f, backend=backend)
    batch = mesh.batch(2)
    centres = shank_sphere_centers(SPEC, 0.05, preload=0.002)
    batch.centers[:] = centres
    batch.radii[:] = 0.05
    batch.velocities[:] = [[0.0, 0.1, 0.0], [0.01, -0.3, 0.02]]
    batch.angular_velocities[:] = [[0.0, 0.0, 1.0], [2.0, 0.0, 0.0]]
    batch.ref_points[:] = [0.0, 0.0, 0.0]
    total = batch.run()
    ref = mesh.contact(centres, 0.05, batch.velocities, batch.angular_velocities, [0.0, 0.0, 0.0])
    assert total == ref.n_springs.sum() > 0
    np.testing.assert_array_equal(batch.force, ref.force)
    np.testing.assert_array_equal(batch.torque, ref.torque)
    batch.centers[1, 0] -= 0.01  # pull sphere 1 away from the wall: its outputs update in place
    batch.run()
    assert batch.springs[1] == 0 and np.array_equal(batch.force[1], np.zeros(3))
    np.testing.assert_array_equal(batch.point[1], batch.centers[1])
    batch.velocities[1, 2] = math.nan
    with pytest.raises(ValueError, match="EFM sphere 1"):
        batch.run()
    assert not np.any(batch.outputs)  # a failed step leaves no stale force behind
