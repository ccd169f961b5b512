"""The EFM kernel's block culling (`efm_contact_blocked`, what `EfmBatch` and the plant's contact pass
call) against the plain face loop (`efm_contact`): bitwise the same outputs, in and out of contact."""

from __future__ import annotations

import numpy as np
import pytest

from hil_sim import efm
from hil_sim.orthosis import OrthosisGeometry, cuff_efm


@pytest.fixture(scope="module")
def mesh():
    m = cuff_efm(OrthosisGeometry())
    if m.backend != "c":
        pytest.skip("EFM C kernel unavailable here")
    return m


def _plain(mesh, inputs: np.ndarray) -> tuple[int, np.ndarray]:
    out = np.zeros((len(inputs), 11))
    inp = np.ascontiguousarray(inputs)
    n = mesh._fn(mesh.n_faces, mesh._addr_cen, mesh._addr_area, mesh._addr_lo, mesh._addr_hi, len(inp),
                 inp.ctypes.data, mesh._addr_par, out.ctypes.data)
    return n, out


def test_blocks_cover_every_face_in_order(mesh):
    c = mesh.centroids
    assert mesh.n_blocks == -(-mesh.n_faces // efm.EFM_BLOCK)
    for i, b in enumerate(mesh._blocks.T):
        faces = c[i * efm.EFM_BLOCK:(i + 1) * efm.EFM_BLOCK]
        assert np.all(faces >= b[:3]) and np.all(faces <= b[3:])


def test_blocked_kernel_bitwise_the_plain_loop(mesh):
    rng = np.random.default_rng(7)
    lo, hi = mesh.centroids.min(0), mesh.centroids.max(0)
    batch = efm.EfmBatch(mesh, 8)
    in_contact = out_of_contact = 0
    for _ in range(300):
        c = rng.uniform(lo - 0.03, hi + 0.03, size=(8, 3))
        c[:, 0] = rng.uniform(-0.01, 0.03, size=8)        # around the shin, some pressing into the cuff
        batch.centers[:] = c
        batch.radii[:] = rng.uniform(0.02, 0.06, size=8)
        batch.velocities[:] = rng.normal(0.0, 0.3, size=(8, 3))
        batch.angular_velocities[:] = rng.normal(0.0, 2.0, size=(8, 3))
        batch.ref_points[:] = rng.normal(0.0, 0.05, size=(8, 3))
        n = batch.run()
        n_plain, out = _plain(mesh, batch.inputs)
        assert n == n_plain
        np.testing.assert_array_equal(batch.outputs, out)
        in_contact += int(np.sum(batch.springs > 0))
        out_of_contact += int(np.sum(batch.springs == 0))
    assert in_contact > 200 and out_of_contact > 200          # both cases exercised, sphere by sphere


def test_blocked_kernel_bad_input_still_raises(mesh):
    batch = efm.EfmBatch(mesh, 2)
    batch.radii[:] = 0.05
    batch.centers[1, 0] = np.nan
    with pytest.raises(ValueError, match="EFM sphere 1"):
        batch.run()


def test_step_loop_restores_mujoco_timer_callback():
    """The C step loop turns MuJoCo's stage timers off during a run and puts the callback back."""
    import ctypes

    from hil_sim import plant_kernel
    from hil_sim.physics_plant import MujocoPlant

    if not plant_kernel.available():
        pytest.skip("plant kernel unavailable here")
    cb = ctypes.c_void_p.in_dll(plant_kernel._mujoco_lib(), "mjcb_time")
    before = cb.value
    plant = MujocoPlant()
    if plant.step_backend != "c":
        pytest.skip("C step loop not in use")
    plant.step(10)
    assert cb.value == before
    assert plant._loop._args.timer_cb == ctypes.addressof(cb)
