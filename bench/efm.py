"""EFM speed, µs per call on the cuff mesh: the pure function, the cached fast path (`EfmMesh.contact`
with the C and the numpy backend, and the allocation-free `EfmBatch.run`), for 1 and 2 shank spheres,
with OpenSim's own ElasticFoundationForce (set state + realize to Dynamics, 1 sphere) beside them.

    .venv/bin/python -m bench.efm [--quick]

All variants run in this one process on the same sequence of sphere states (both spheres pressed
0.5-2.5 mm into the cuff, sliding and spinning). Each figure is the median of several repeats of a timed
loop. The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections.abc import Callable

import numpy as np

from hil_sim.cuff_mesh import CuffSpec, load_cuff_mesh, shank_sphere_centers
from hil_sim.efm import (
    EFM_PARAM_KEYS,
    TABLE_I_EFM,
    EfmMesh,
    compiled_kernel_available,
    elastic_foundation_force,
)

SPHERE_RADIUS = 0.05  # m


def states(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """n states of both spheres: centres (2, 3), velocities (2, 3), angular velocities (2, 3)."""
    rng = np.random.default_rng(seed)
    base = shank_sphere_centers(CuffSpec(), SPHERE_RADIUS)
    out = []
    for i in range(n):
        phase = 2 * np.pi * i / n
        c = base + np.array([0.0005 + 0.001 * (1 + np.sin(phase)), 0.005 * np.cos(phase), 0.004 * np.sin(2 * phase)])
        out.append((c, rng.normal(0, 0.1, (2, 3)), rng.normal(0, 2.0, (2, 3))))
    return out


def time_per_call(fn: Callable[[int], object], n_states: int, calls: int, repeats: int) -> float:
    """Median over repeats of the mean wall time of one call, µs."""
    fn(0)
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(calls):
            fn(i % n_states)
        samples.append((time.perf_counter() - t0) / calls * 1e6)
    return statistics.median(samples)


def opensim_realize_us(seq, calls: int, repeats: int) -> float | None:
    """OpenSim 4.x: one sphere on a free body against the same ground-fixed cuff mesh, set the state and
    realize to Dynamics (EFM is the only force): µs per call. None when opensim is not importable."""
    try:
        import opensim as osim
    except ImportError:
        return None
    from hil_sim.cuff_mesh import ASSET_DIR, CUFF_OBJ_NAME

    model = osim.Model()
    model.setGravity(osim.Vec3(0.0, 0.0, 0.0))
    ball = osim.Body("ball", 1.0, osim.Vec3(0.0), osim.Inertia(1e-3, 1e-3, 1e-3))
    model.addBody(ball)
    joint = osim.FreeJoint("free", model.getGround(), ball)
    model.addJoint(joint)
    mesh_file = str(ASSET_DIR / CUFF_OBJ_NAME)
    model.addContactGeometry(osim.ContactMesh(mesh_file, osim.Vec3(0.0), osim.Vec3(0.0), model.getGround(), "mesh"))
    model.addContactGeometry(osim.ContactSphere(SPHERE_RADIUS, osim.Vec3(0.0), ball, "sphere"))
    force = osim.ElasticFoundationForce()
    for name in ("mesh", "sphere"):
        force.addGeometry(name)
    p = TABLE_I_EFM
    force.setStiffness(p.stiffness)
    force.setDissipation(p.dissipation)
    force.setStaticFriction(p.static_friction)
    force.setDynamicFriction(p.dynamic_friction)
    force.setViscousFriction(p.viscous_friction)
    force.setTransitionVelocity(p.transition_velocity)
    model.addForce(force)
    state = model.initSystem()
    q = [joint.get_coordinates(i) for i in range(6)]
    for c in q[:3]:
        c.setValue(state, 0.0, False)

    def call(i: int) -> None:
        c, v, w = seq[i]
        for k in range(3):
            q[3 + k].setValue(state, float(c[0, k]), False)
            q[k].setSpeedValue(state, float(w[0, k]))
            q[3 + k].setSpeedValue(state, float(v[0, k]))
        model.realizeDynamics(state)

    return time_per_call(call, len(seq), calls, repeats)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer calls (a few seconds)")
    args = parser.parse_args(argv)
    calls, repeats = (500, 3) if args.quick else (4000, 7)
    v, f = load_cuff_mesh()
    seq = states(64)
    params = {k: getattr(TABLE_I_EFM, k) for k in EFM_PARAM_KEYS}
    r2 = np.full(2, SPHERE_RADIUS)

    def pure(n_spheres: int) -> Callable[[int], object]:
        def call(i: int) -> None:
            c, vel, w = seq[i]
            for s in range(n_spheres):
                elastic_foundation_force(v, f, c[s], SPHERE_RADIUS, vel[s], params, w[s])

        return call

    def fast(mesh: EfmMesh, n_spheres: int) -> Callable[[int], object]:
        ref = np.zeros(3)
        radii = r2[:n_spheres]

        def call(i: int) -> None:
            c, vel, w = seq[i]
            mesh.contact(c[:n_spheres], radii, vel[:n_spheres], w[:n_spheres], ref)

        return call

    def batched(mesh: EfmMesh, n_spheres: int) -> Callable[[int], object]:
        """The allocation-free path: write the batch's input views, run, read its output views."""
        batch = mesh.batch(n_spheres)
        batch.radii[:] = SPHERE_RADIUS
        batch.ref_points[:] = 0.0

        def call(i: int) -> None:
            c, vel, w = seq[i]
            batch.centers[:] = c[:n_spheres]
            batch.velocities[:] = vel[:n_spheres]
            batch.angular_velocities[:] = w[:n_spheres]
            batch.run()

        return call

    results: dict[str, float | None] = {}
    results["pure_1_sphere_us"] = time_per_call(pure(1), len(seq), max(calls // 10, 50), repeats)
    results["pure_2_spheres_us"] = time_per_call(pure(2), len(seq), max(calls // 10, 50), repeats)
    numpy_mesh = EfmMesh(v, f, backend="numpy")
    results["fast_numpy_1_sphere_us"] = time_per_call(fast(numpy_mesh, 1), len(seq), calls // 4, repeats)
    results["fast_numpy_2_spheres_us"] = time_per_call(fast(numpy_mesh, 2), len(seq), calls // 4, repeats)
    has_c = compiled_kernel_available()
    if has_c:
        c_mesh = EfmMesh(v, f, backend="c")
        results["fast_c_1_sphere_us"] = time_per_call(fast(c_mesh, 1), len(seq), calls, repeats)
        results["fast_c_2_spheres_us"] = time_per_call(fast(c_mesh, 2), len(seq), calls, repeats)
        results["batch_c_1_sphere_us"] = time_per_call(batched(c_mesh, 1), len(seq), calls, repeats)
        results["batch_c_2_spheres_us"] = time_per_call(batched(c_mesh, 2), len(seq), calls, repeats)
    results["opensim_realize_dynamics_1_sphere_us"] = opensim_realize_us(seq, max(calls // 10, 50), repeats)
    springs = np.mean([numpy_mesh.contact(c, r2, vel, w).n_springs.sum() for c, vel, w in seq])
    best = results.get("batch_c_2_spheres_us") or results["fast_numpy_2_spheres_us"]
    summary = {
        "bench": "efm",
        "n_faces": int(f.shape[0]),
        "mean_springs_in_contact_2_spheres": float(springs),
        "c_kernel": has_c,
        **{k: (round(x, 3) if x is not None else None) for k, x in results.items()},
        "speedup_fast_vs_pure_2_spheres": round(results["pure_2_spheres_us"] / best, 1),
        "fast_2_spheres_us": round(best, 3),
        "calls": calls,
        "repeats": repeats,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    for key, value in summary.items():
        if key.endswith("_us") and value is not None:
            print(f"{key:40s} {value:10.2f} µs")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
