"""Offscreen pictures of the human + orthosis model (MuJoCo `Renderer`; set MUJOCO_GL=egl headless).

    python -m hil_sim.render --out docs/img/walking_orthosis.png [--time 2.5] [--width 640 --height 720]

Runs the plant walking (reference-driven `SpringTrackingDriver`, orthosis assisting in 30-60 % of the
cycle) for `--time` seconds and saves a two-panel PNG: the whole body from the right, and a close-up of
the right shank with the orthosis (foot plate, strut, cuff, upper band, cable) and the contact spheres.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402  (MUJOCO_GL must be set before the import)

from hil_sim.model import ModelVariant  # noqa: E402
from hil_sim.physics_plant import MujocoPlant, SpringTrackingDriver  # noqa: E402


def _camera(lookat: np.ndarray, distance: float, azimuth: float = 90.0, elevation: float = -8.0) -> mujoco.MjvCamera:
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = lookat
    cam.distance = distance
    cam.azimuth = azimuth
    cam.elevation = elevation
    return cam


def render_views(plant: MujocoPlant, width: int = 480, height: int = 720) -> np.ndarray:
    """(height, 2*width, 3) uint8: whole body | right-shank close-up, both seen from the right side."""
    m, d = plant.model, plant.data
    mujoco.mj_forward(m, d)
    opt = mujoco.MjvOption()
    opt.flags[mujoco.mjtVisFlag.mjVIS_TENDON] = True
    m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
    m.vis.global_.offheight = max(m.vis.global_.offheight, height)
    with mujoco.Renderer(m, height, width) as r:
        pelvis = d.xpos[m.body("pelvis").id].copy()
        r.update_scene(d, _camera(pelvis + np.array([0.0, 0.0, -0.15]), 2.3), opt)
        body = r.render()
        shank = d.xpos[m.body("tibia_r").id] * 0.5 + d.xpos[m.body("talus_r").id] * 0.5
        r.update_scene(d, _camera(shank + np.array([0.0, 0.0, -0.05]), 0.9, azimuth=100.0), opt)
        close = r.render()
    return np.concatenate([body, close], axis=1)


def render_walking(out: Path, sim_time: float = 2.5, width: int = 480, height: int = 720) -> Path:
    """Walk for `sim_time` s and save the two-panel PNG to `out`."""
    import matplotlib.image as mpimg

    variant = ModelVariant.soleus(87.5)
    probe = MujocoPlant(variant)
    plant = MujocoPlant(variant, driver=SpringTrackingDriver(probe.model, vertical_support=5000.0))
    n = int(round(0.02 / plant.dt))
    for _ in range(int(round(sim_time / 0.02))):
        plant.set_actuator_command(1.0 if 0.3 < plant.truth().gait_phase < 0.6 else 0.0)
        plant.step(n)
    img = render_views(plant, width, height)
    out.parent.mkdir(parents=True, exist_ok=True)
    mpimg.imsave(out, img)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/img/walking_orthosis.png"))
    ap.add_argument("--time", type=float, default=2.5, help="simulated walking time before the frame, s")
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument("--height", type=int, default=720)
    args = ap.parse_args(argv)
    if args.time <= 0 or args.width < 16 or args.height < 16:
        ap.error("--time must be > 0 s and the image at least 16x16 pixels")
    path = render_walking(args.out, args.time, args.width, args.height)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
