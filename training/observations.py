"""Observation vectors of the two stages, in the policy contract's order (policy_export.contract).

Human (37): 18 muscle activations, 7 angles (pelvis tilt, hip/knee/ankle r, l), the same 7 velocities,
pelvis forward velocity, 4 GRFs in body weights. Orthosis (8): right ankle angle/velocity, orthosis
angle/velocity, GRF right vertical/horizontal, left vertical/horizontal (BW).
"""

from __future__ import annotations

import numpy as np

from policy_export.contract import HUMAN_OBSERVATION_NAMES, ORTHOSIS_OBSERVATION_NAMES

HUMAN_ANGLE_JOINTS = ("pelvis_tilt", "hip_flexion_r", "knee_angle_r", "ankle_angle_r",
                      "hip_flexion_l", "knee_angle_l", "ankle_angle_l")
assert len(HUMAN_OBSERVATION_NAMES) == 37 and len(ORTHOSIS_OBSERVATION_NAMES) == 8


def human_observation(act: np.ndarray, angles: np.ndarray, velocities: np.ndarray, pelvis_v: float,
                      grf_r: np.ndarray, grf_l: np.ndarray, body_weight_n: float) -> np.ndarray:
    """The 37-vector. grf_* are [horizontal, vertical] N; output GRFs in BW (vertical first)."""
    bw = float(body_weight_n)
    return np.concatenate([
        np.asarray(act, dtype=float), np.asarray(angles, dtype=float), np.asarray(velocities, dtype=float),
        [pelvis_v, grf_r[1] / bw, grf_r[0] / bw, grf_l[1] / bw, grf_l[0] / bw],
    ]).astype(np.float32)


def orthosis_observation(ankle: float, ankle_v: float, orth: float, orth_v: float, grf_r: np.ndarray,
                         grf_l: np.ndarray, body_weight_n: float) -> np.ndarray:
    """The 8-vector in ORTHOSIS_OBSERVATION_NAMES order (GRFs [horizontal, vertical] N in, BW out)."""
    bw = float(body_weight_n)
    return np.array([ankle, ankle_v, orth, orth_v, grf_r[1] / bw, grf_r[0] / bw, grf_l[1] / bw, grf_l[0] / bw],
                    dtype=np.float32)


def delayed_observation(buffer, observation: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Observation delay line: append `observation` (NaN/inf -> 0) to `buffer` (a deque whose maxlen is
    delay steps + 1) and return a copy of its oldest entry, multiplied by `mask` if given (the
    observation-masking relevance analysis)."""
    buffer.append(np.nan_to_num(observation, nan=0.0, posinf=0.0, neginf=0.0))
    out = buffer[0].copy()
    return out if mask is None else out * mask
