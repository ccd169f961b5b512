"""Generate ``calibration/reference_profiles.json`` from the OpenSim reference gait vendored in hil_sim/assets/gait10dof18musc/reference.

Run: ``python -m calibration.make_reference_profiles [--data DIR] [-o FILE]``.

One right gait cycle (right heel strike to the next) of subject01's walk is resampled at 0..100 %
(101 points): ankle angle (rad, dorsiflexion +) and velocity (rad/s) from inverse kinematics,
vertical and horizontal ground reaction forces of both feet in body weights. The orthosis angle and
velocity profiles equal the ankle's (the orthosis joint is aligned with the ankle in the model).
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np

DEFAULT_DATA = Path(__file__).resolve().parents[1] / "hil_sim" / "assets" / "gait10dof18musc" / "reference"
DEFAULT_OUT = Path(__file__).with_name("reference_profiles.json")
CONTACT_N = 20.0  # vertical force threshold for foot contact in the force-plate data, N
N_POINTS = 101


def read_storage(path: Path) -> tuple[list[str], np.ndarray, bool]:
    """Read an OpenSim Storage/.mot file: (column names, table, in_degrees)."""
    lines = path.read_text().splitlines()
    end = next(i for i, line in enumerate(lines) if line.strip().lower() == "endheader")
    in_degrees = any(line.strip().lower() == "indegrees=yes" for line in lines[:end])
    names = lines[end + 1].split()
    table = np.array([[float(x) for x in line.split()] for line in lines[end + 2 :] if line.strip()])
    return names, table, in_degrees


def _heel_strikes(t: np.ndarray, fy: np.ndarray) -> np.ndarray:
    on = fy > CONTACT_N
    idx = np.flatnonzero(on[1:] & ~on[:-1]) + 1
    return t[idx]


def build_profiles(data_dir: Path) -> dict:
    """Profiles of one right gait cycle, as a JSON-ready dict."""
    grf_names, grf, _ = read_storage(data_dir / "subject01_walk_grf.mot")
    ik_names, ik, ik_deg = read_storage(data_dir / "subject01_walk_IK.mot")
    tg = grf[:, 0]
    col = {n: i for i, n in enumerate(grf_names)}
    fy_r, fx_r = grf[:, col["ground_force_vy"]], grf[:, col["ground_force_vx"]]
    fy_l, fx_l = grf[:, col["1_ground_force_vy"]], grf[:, col["1_ground_force_vx"]]
    hs = _heel_strikes(tg, fy_r)
    if len(hs) < 2:
        raise RuntimeError(f"need two right heel strikes in {data_dir}, found {len(hs)}")
    t0, t1 = float(hs[0]), float(hs[1])
    tt = np.linspace(t0, t1, N_POINTS)
    cyc = (tg >= t0) & (tg < t1)
    bw = float(np.mean(fy_r[cyc] + fy_l[cyc]))  # body weight = mean total vertical GRF over the cycle, N

    ti = ik[:, 0]
    ankle = ik[:, ik_names.index("ankle_angle_r")]
    if ik_deg:
        ankle = np.deg2rad(ankle)
    ankle_vel = np.gradient(ankle, ti)
    profiles = {
        "ankle_angle_r": np.interp(tt, ti, ankle),
        "ankle_velocity_r": np.interp(tt, ti, ankle_vel),
        "grf_r_vertical": np.interp(tt, tg, fy_r) / bw,
        "grf_r_horizontal": np.interp(tt, tg, fx_r) / bw,
        "grf_l_vertical": np.interp(tt, tg, fy_l) / bw,
        "grf_l_horizontal": np.interp(tt, tg, fx_l) / bw,
    }
    profiles["orthosis_angle"] = profiles["ankle_angle_r"]
    profiles["orthosis_velocity"] = profiles["ankle_velocity_r"]
    stance = fy_r[(tg >= t0) & (tg < t1)] > CONTACT_N
    sources = []
    for name in ("subject01_walk_grf.mot", "subject01_walk_IK.mot"):
        digest = hashlib.sha256((data_dir / name).read_bytes()).hexdigest()
        sources.append({"file": name, "sha256": digest})
    return {
        "description": "Mean right gait cycle of the OpenSim gait10dof18musc subject01 reference walk",
        "units": {"angle": "rad", "velocity": "rad/s", "grf": "BW"},
        "body_weight_n": bw,
        "cycle_duration_s": t1 - t0,
        "stance_fraction": float(stance.mean()),
        "percent": np.linspace(0.0, 100.0, N_POINTS).round(3).tolist(),
        "profiles": {k: np.round(v, 6).tolist() for k, v in profiles.items()},
        "sources": sources,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="OpenSim reference folder")
    ap.add_argument("-o", "--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    out = build_profiles(args.data)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out} (cycle {out['cycle_duration_s']:.3f} s, stance {out['stance_fraction']:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
