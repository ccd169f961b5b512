"""Reference (simulation) gait-cycle profiles of the policy observations, 0..100 % of a right cycle.

Source, in order: an explicit JSON file; ``hil_sim.reference.ReferenceGait`` when that package and its
data are installed; else the profile file shipped beside this module (made by
``python -m calibration.make_reference_profiles``). Angles rad, velocities rad/s, forces in BW.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calibration.errors import CalibrationError

SHIPPED_PROFILES = Path(__file__).with_name("reference_profiles.json")
N_POINTS = 101


@dataclass(frozen=True)
class ReferenceProfiles:
    """Profiles (name -> array of N_POINTS) at ``percent`` (0..100) of the gait cycle."""

    percent: np.ndarray
    profiles: dict[str, np.ndarray]
    body_weight_n: float
    cycle_duration_s: float
    source: str

    def profile(self, name: str) -> np.ndarray:
        try:
            return self.profiles[name]
        except KeyError:
            raise CalibrationError(
                f"reference profiles ({self.source}) have no {name!r}; they have {sorted(self.profiles)}"
            ) from None


def load_reference_file(path: str | Path) -> ReferenceProfiles:
    """Read a profile JSON file (layout of reference_profiles.json)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
        percent = np.asarray(data["percent"], dtype=float)
        profiles = {k: np.asarray(v, dtype=float) for k, v in data["profiles"].items()}
        bw = float(data["body_weight_n"])
        dur = float(data["cycle_duration_s"])
    except FileNotFoundError:
        raise CalibrationError(f"reference profile file {p} not found") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(
            f"{p}: not a reference profile file ({exc}); regenerate it with "
            "python -m calibration.make_reference_profiles"
        ) from None
    bad = [k for k, v in profiles.items() if v.shape != percent.shape or not np.isfinite(v).all()]
    if bad:
        raise CalibrationError(f"{p}: profiles {bad} do not match 'percent' ({percent.size} points) or are not finite")
    for need in ("ankle_angle_r", "grf_r_vertical"):
        if need not in profiles:
            raise CalibrationError(f"{p}: the reference needs a {need!r} profile; it has {sorted(profiles)}")
    return ReferenceProfiles(percent, complete_profiles(profiles, percent, dur), bw, dur, str(p))


def complete_profiles(profiles: dict[str, np.ndarray], percent: np.ndarray, cycle_s: float) -> dict[str, np.ndarray]:
    """Fill derived profiles a reference may omit: orthosis angle = ankle angle, velocities = the time
    derivative of the angle (rad/s over a cycle of ``cycle_s`` seconds)."""
    out = dict(profiles)
    out.setdefault("orthosis_angle", out["ankle_angle_r"])
    vel = np.gradient(out["ankle_angle_r"], percent) * 100.0 / cycle_s
    out.setdefault("ankle_velocity_r", vel)
    out.setdefault("orthosis_velocity", out["ankle_velocity_r"])
    return out


@functools.lru_cache(maxsize=1)
def reference_from_hil_sim() -> ReferenceProfiles | None:
    """Profiles sampled from hil_sim.reference.ReferenceGait, or None when it is not available (cached)."""
    try:
        from hil_sim.reference import ReferenceGait  # optional: the simulator package
    except ImportError:
        return None
    try:
        gait = ReferenceGait()
    except Exception:  # noqa: BLE001 - reference data not installed: fall back to the shipped file
        return None
    pct = np.linspace(0.0, 100.0, N_POINTS)
    ia = gait.index("ankle_angle_r")
    rows = [gait.at_phase(min(p / 100.0, 1.0 - 1e-9)) for p in pct]
    bw = float(gait.body_weight_n)
    ankle = np.array([s.q[ia] for s in rows])
    ankle_v = np.array([s.qd[ia] for s in rows])
    profiles = {
        "ankle_angle_r": ankle,
        "ankle_velocity_r": ankle_v,
        "orthosis_angle": ankle,
        "orthosis_velocity": ankle_v,
        "grf_r_vertical": np.array([s.grf_r[1] for s in rows]) / bw,
        "grf_r_horizontal": np.array([s.grf_r[0] for s in rows]) / bw,
        "grf_l_vertical": np.array([s.grf_l[1] for s in rows]) / bw,
        "grf_l_horizontal": np.array([s.grf_l[0] for s in rows]) / bw,
    }
    return ReferenceProfiles(pct, profiles, bw, float(gait.period), "hil_sim.reference.ReferenceGait")


def load_reference(path: str | Path | None = None) -> ReferenceProfiles:
    """The reference profiles: ``path`` if given, else hil_sim's reference gait, else the shipped file."""
    if path is not None:
        return load_reference_file(path)
    ref = reference_from_hil_sim()
    return ref if ref is not None else load_reference_file(SHIPPED_PROFILES)


def profiles_from_cycles(t: np.ndarray, start: np.ndarray, end: np.ndarray, signals: dict[str, np.ndarray],
                         body_weight_n: float, source: str) -> ReferenceProfiles:
    """Reference profiles as the mean gait cycle of simulated signals (e.g. a simulator's truth).

    ``signals`` maps observation names to time series at ``t`` (s) in observation units; cycles run
    from ``start[i]`` to ``end[i]`` (right heel strikes).
    """
    pct = np.linspace(0.0, 100.0, N_POINTS)
    frac = pct / 100.0
    tq = start[:, None] + (end - start)[:, None] * frac[None, :]
    profiles = {k: np.interp(tq.ravel(), t, np.asarray(v, dtype=float)).reshape(tq.shape).mean(axis=0)
                for k, v in signals.items()}
    dur = float(np.mean(end - start))
    return ReferenceProfiles(pct, complete_profiles(profiles, pct, dur), float(body_weight_n), dur, source)


def save_reference_file(ref: ReferenceProfiles, path: str | Path) -> Path:
    """Write profiles in the reference_profiles.json layout (readable by load_reference_file)."""
    p = Path(path)
    p.write_text(json.dumps({
        "description": ref.source,
        "body_weight_n": ref.body_weight_n,
        "cycle_duration_s": ref.cycle_duration_s,
        "percent": ref.percent.tolist(),
        "profiles": {k: np.asarray(v).tolist() for k, v in ref.profiles.items()},
    }, indent=1) + "\n")
    return p
