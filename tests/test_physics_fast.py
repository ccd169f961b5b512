"""The opt-in fast configuration (5 ms physics step, `ModelVariant(timestep=0.005)`) walks stably with the
spring walk and stays close to the default 2.5 ms walk; the default stays 2.5 ms. (The hybrid driver's
stiff springs diverge at 5 ms - BENCHMARKS.md `## physics` - so the fast step is for the spring walk.)"""

import numpy as np
import pytest

from hil_sim.model import ModelVariant, build_model
from hil_sim.physics_plant import MujocoPlant, SpringTrackingDriver

JOINTS = ("hip_flexion_r", "knee_angle_r", "ankle_angle_r", "hip_flexion_l", "knee_angle_l", "ankle_angle_l")


def _walk(dt: float, seconds: float):
    """Spring walk from reset with the actuator firing in 30-60 % of each cycle;
    samples every 5 ms: joint angles (rad), vertical GRF per foot (BW), deepest foot-sphere overlap (m),
    lowest body geom / pelvis height (m)."""
    v = ModelVariant.soleus(87.5, timestep=dt)
    p = MujocoPlant(v)
    p = MujocoPlant(v, driver=SpringTrackingDriver(p.model, vertical_support=5000.0))
    qadr = [p.model.joint(j).qposadr[0] for j in JOINTS]
    n = int(round(0.005 / dt))
    q, g, overlap, pelvis = [], [], 0.0, np.inf
    for k in range(int(round(seconds / 0.005))):
        if k % 10 == 0:
            phase = p.truth().gait_phase
            p.set_actuator_command(1.0 if 0.3 < phase < 0.6 else 0.0)
        p.step(n)
        assert np.isfinite(p.data.qpos).all() and np.isfinite(p.data.qvel).all(), f"non-finite at {p.time} s"
        assert not p.fallen, f"fell at {p.time:.2f} s"
        q.append(p.data.qpos[qadr].copy())
        f = p.grf()
        g.append((f[0, 1], f[1, 1]))
        overlap = max(overlap, float(np.max(p._sphere_radii - p.data.geom_xpos[p._sphere_geoms, 2])))
        pelvis = min(pelvis, float(p.data.xpos[p._pelvis_body, 2]))
    return p, np.array(q), np.array(g) / p.body_weight, overlap, pelvis


def test_default_timestep_is_unchanged():
    assert ModelVariant().timestep == 0.0025
    assert build_model(ModelVariant()).opt.timestep == 0.0025
    assert MujocoPlant().dt == 0.0025


def test_fast_timestep_walks_12_s_stably_and_close_to_the_default():
    p5, q5, g5, overlap5, pelvis5 = _walk(0.005, 12.0)
    p2, q2, g2, overlap2, pelvis2 = _walk(0.0025, 12.0)
    assert p5.dt == 0.005 and p5.time == pytest.approx(12.0)
    # no penetration: the feet sink by their Hertz overlap only (a few cm at most), the pelvis stays up
    assert overlap5 < 0.04 and pelvis5 > 0.85
    # both feet carry load in turn (a walk, not a stand or a hop)
    assert (g5[100:, 0] > 0.5).any() and (g5[100:, 1] > 0.5).any()
    assert (g5[100:, 0] < 0.02).any() and (g5[100:, 1] < 0.02).any()
    # close to the 2.5 ms walk (measured 0.2-0.6 deg RMSE over 20 s; GRF peaks ~30 % higher at 5 ms)
    rmse = np.degrees(np.sqrt(np.mean((q5 - q2) ** 2, axis=0)))
    assert rmse.max() < 1.5, dict(zip(JOINTS, rmse.round(2)))
    assert abs(g5[100:].mean() - g2[100:].mean()) < 0.05 * g2[100:].mean()
    assert g5[100:].max() < 1.5 * g2[100:].max()
