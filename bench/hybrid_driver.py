"""The hybrid human driver (`hil_sim.hybrid_driver.AnkleMuscleDriver`) on the HIL plant: does the right
soleus weakness show, is the walk sound, how fast is it, and does a push-off assist help?

    python -m bench.hybrid_driver [--duration 10] [--quick] [--path-points kinematic|joints]

For omega = 0 / 75 / 87.5 / 93.75 % (right soleus keeps 100 / 25 / 12.5 / 6.25 % of its force), the
plant `MujocoPlant` (scaled gait10dof18musc + orthosis, Hunt-Crossley feet, EFM cuff) walks `duration`
seconds with the orthosis actuator off. Reported per omega: right-ankle RMSE to the reference (deg, the
whole run, as `afo-hil demo` computes it), the mean error over the plant's right stance (deg, + =
dorsiflexion), fallen / NaN, vertical GRF peaks per foot after the first 0.5 s (body weights; the landing
right after reset apart), real-time factor (single
process, wall clock; the machine is shared, so it varies with load). Then the same for a hand-made
push-off assist (`PushOffAssist`: command = clip(gain * (ankle - reference), 0, 1) while the right
foot is loaded, i.e. plantarflexion help when the ankle is too dorsiflexed in stance). The driver's gains
are those of `hil_sim/hybrid_driver.yaml` (printed first). Also reported: the peak plantarflexion torque the
right soleus actually delivers (N*m; healthy in the omega 0 row, i.e. what a weakness of omega removes is
about omega times that), the peak orthosis torque, and the reference (mass-scaled ID) peak plantarflexion
moment, to check that the actuator can supply what the weakness takes away.
`--path-points` (default kinematic, as `afo-hil demo` with hil_sim/default_hil.yaml): the plant's moving
muscle path points moved kinematically (OpenSim's way, `hil_sim.path_points`) or as the conversion's slide
joints; the JSON says which.
Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import time

import numpy as np

from hil_sim.hybrid_driver import GAINS_YAML, AnkleMuscleDriver, default_ankle_gains
from hil_sim.model import ModelVariant
from hil_sim.physics_plant import MujocoPlant
from hil_sim.plant import PATH_POINT_MODES

SEVERITIES = (0.0, 75.0, 87.5, 93.75)
SETTLE_S = 0.5


class PushOffAssist:
    """Hand-made assist: u = clip(gain * (ankle - ankle_ref), 0, 1) while right vertical GRF > load_bw."""

    def __init__(self, gain_per_rad: float = 4.0, load_bw: float = 0.2):
        self.gain, self.load_bw = gain_per_rad, load_bw

    def __call__(self, truth, ankle_ref: float) -> float:
        if truth.grf_r[1] < self.load_bw * truth.body_weight:
            return 0.0
        return float(min(1.0, max(0.0, self.gain * (truth.ankle_angle_r - ankle_ref))))


def walk(omega: float, duration: float, assist=None, seed: int = 0, control_dt: float = 0.005,
         path_points: str = "kinematic") -> dict:
    """Walk the plant with the hybrid driver; the orthosis command is updated every control_dt (s)."""
    plant = MujocoPlant(ModelVariant.soleus(omega), path_points=path_points)
    drv = AnkleMuscleDriver(plant.model, weakness=plant.variant.weakness)
    plant.driver = drv
    plant.control_every = 1
    plant.reset(seed)
    n = max(1, int(round(control_dt / plant.dt)))
    err, stance_err, grf_r, grf_l, torque, soleus = [], [], [], [], [], []
    k_sol = drv.muscle_names.index("soleus_r")
    fallen, nan = False, False
    grf0 = 0.0
    t0 = time.perf_counter()
    while plant.time < duration - 1e-9:
        tr = plant.truth()
        q_ref = drv.ankle_reference(plant.time)[0]
        plant.set_actuator_command(assist(tr, q_ref) if assist is not None else 0.0)
        plant.step(n)
        tr = plant.truth()
        if not all(math.isfinite(v) for v in (tr.ankle_angle_r, tr.grf_r[1], tr.grf_l[1])):
            nan = True
            break
        if tr.fallen:
            fallen = True
            break
        e = tr.ankle_angle_r - drv.ankle_reference(plant.time)[0]
        err.append(e)
        if tr.grf_r[1] > 0.05 * tr.body_weight:
            stance_err.append(e)
        if plant.time >= SETTLE_S:          # the first steps after reset land the body: reported apart
            grf_r.append(tr.grf_r[1] / tr.body_weight)
            grf_l.append(tr.grf_l[1] / tr.body_weight)
        else:
            grf0 = max(grf0, tr.grf_r[1] / tr.body_weight, tr.grf_l[1] / tr.body_weight)
        torque.append(tr.assist_torque)
        soleus.append(drv.muscle_torques(plant.data)[k_sol])
    wall = time.perf_counter() - t0
    e = np.degrees(np.asarray(err))
    return {
        "omega_pct": omega, "path_points": path_points, "seconds_walked": round(plant.time, 3), "fallen": fallen, "nan": nan,
        "ankle_rmse_deg": round(float(np.sqrt(np.mean(e**2))), 3) if e.size else None,
        "stance_mean_error_deg": round(float(np.degrees(np.mean(stance_err))), 3) if stance_err else None,
        "grf_peak_right_bw": round(float(np.max(grf_r)), 3) if grf_r else None,
        "grf_peak_left_bw": round(float(np.max(grf_l)), 3) if grf_l else None,
        "grf_peak_first_0p5s_bw": round(float(grf0), 3),
        "peak_assist_torque_nm": round(float(np.max(np.abs(torque))), 2) if torque else 0.0,
        "peak_soleus_plantarflexion_nm": round(float(-np.min(soleus)), 2) if soleus else 0.0,
        "realtime_factor": round(plant.time / wall, 2),
    }


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--quick", action="store_true", help="3 s per run")
    ap.add_argument("--path-points", choices=PATH_POINT_MODES, default="kinematic",
                    help="plant's moving muscle path points (default kinematic, as the demo's default_hil.yaml)")
    args = ap.parse_args(argv)
    dur = 3.0 if args.quick else args.duration
    rows = []
    gains = dataclasses.asdict(default_ankle_gains())
    print(json.dumps({"driver_gains": gains, "gains_file": str(GAINS_YAML)}), flush=True)
    for w in SEVERITIES:
        r = walk(w, dur, path_points=args.path_points)
        print(json.dumps(r), flush=True)
        rows.append(r)
    assisted = []
    for w in SEVERITIES[1:]:
        r = walk(w, dur, assist=PushOffAssist(), path_points=args.path_points)
        r["assist"] = "PushOffAssist(gain 4/rad, load 0.2 BW)"
        print(json.dumps(r), flush=True)
        assisted.append(r)
    out = {
        "bench": "hybrid_driver", "duration_s": dur, "path_points": args.path_points,
        "driver_gains": gains,
        "unassisted": rows, "push_off_assist": assisted,
        "ankle_rmse_deg": {str(r["omega_pct"]): r["ankle_rmse_deg"] for r in rows},
        "ankle_rmse_assisted_deg": {str(r["omega_pct"]): r["ankle_rmse_deg"] for r in assisted},
        "reference_peak_plantarflexion_moment_nm": round(float(-np.min(
            AnkleMuscleDriver(MujocoPlant(ModelVariant.soleus(0.0)).model)._ank_tab[:, 2])), 1),
        "realtime_factor_mean": round(float(np.mean([r["realtime_factor"] for r in rows + assisted])), 2),
        "machine": f"{platform.machine()} {os.cpu_count()} cpu, python {platform.python_version()}",
        "load_average": os.getloadavg()[0],
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
