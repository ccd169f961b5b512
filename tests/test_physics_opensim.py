"""Our Hunt-Crossley law against OpenSim 4.6's own HuntCrossleyForce (physics we did not write)."""

import numpy as np
import pytest

from hil_sim.contact import HuntCrossleyParams, contact_points, hunt_crossley_forces

osim = pytest.importorskip("opensim")
pytestmark = pytest.mark.opensim

P = HuntCrossleyParams()


def opensim_ball(radius: float):
    """A free planar ball over OpenSim's half-space with Table I Hunt-Crossley parameters."""
    osim.Logger.setLevelString("error")
    m = osim.Model()
    ball = osim.Body("ball", 1.0, osim.Vec3(0), osim.Inertia(0.01, 0.01, 0.01))
    m.addBody(ball)
    m.addJoint(osim.PlanarJoint("free", m.getGround(), ball))
    m.addContactGeometry(osim.ContactHalfSpace(osim.Vec3(0), osim.Vec3(0, 0, -np.pi / 2), m.getGround(), "floor"))
    m.addContactGeometry(osim.ContactSphere(radius, osim.Vec3(0), ball, "sphere"))
    hc = osim.HuntCrossleyForce()
    hc.setStiffness(P.stiffness)
    hc.setDissipation(P.dissipation)
    hc.setStaticFriction(P.static_friction)
    hc.setDynamicFriction(P.dynamic_friction)
    hc.setViscousFriction(P.viscous_friction)
    hc.setTransitionVelocity(P.transition_velocity)
    hc.addGeometry("floor")
    hc.addGeometry("sphere")
    m.addForce(hc)
    return m, hc, m.initSystem()


@pytest.mark.parametrize("radius", [0.035, 0.02])
@pytest.mark.parametrize("depth,vx,vz,w", [
    (0.01, 0.1, -0.2, 0.0),
    (0.004, -0.05, 0.0, 0.0),      # static regime (slip below the transition velocity)
    (0.015, 0.6, 0.1, 0.0),        # separating, sliding fast
    (0.008, 0.2, -0.1, 3.0),       # rolling: the contact point's slip includes w x r
])
def test_force_and_moment_match_opensim(radius, depth, vx, vz, w):
    m, hc, s = opensim_ball(radius)
    cs = m.getCoordinateSet()             # PlanarJoint: rz, tx, ty (OpenSim y up)
    cs.get(0).setValue(s, 0.0)
    cs.get(1).setValue(s, 0.0)
    cs.get(2).setValue(s, radius - depth)
    cs.get(0).setSpeedValue(s, w)
    cs.get(1).setSpeedValue(s, vx)
    cs.get(2).setSpeedValue(s, vz)
    m.realizeDynamics(s)
    labels = hc.getRecordLabels()
    vals = hc.getRecordValues(s)
    rec = {labels.get(i): vals.get(i) for i in range(labels.size())}
    f_os = np.array([rec["huntcrossleyforce.ball.force.X"], rec["huntcrossleyforce.ball.force.Y"]])
    tz_os = rec["huntcrossleyforce.ball.torque.Z"]

    # ours, world z up: centre at height R - depth; point velocity at the contact point includes w x r
    center = np.array([[0.0, 0.0, radius - depth]])
    d, pts = contact_points(center, np.array([radius]))
    r = pts[0] - center[0]                       # from the centre down to the contact point
    # OpenSim rz = rotation about +z (out of the x-y plane); in our x-z plane that is about -y
    v_point = np.array([vx - w * r[2], 0.0, vz])
    f = hunt_crossley_forces(d, np.array([radius]), v_point[None, :], P)[0]
    assert f[[0, 2]] == pytest.approx(f_os, rel=1e-9, abs=1e-9)
    # moment about the ball centre, OpenSim's z (ours: -y)
    tz = r[0] * f[2] - r[2] * f[0]
    assert tz == pytest.approx(tz_os, rel=1e-9, abs=1e-9)
