"""Reward functions of the two training stages (the paper's Eq. 2-10), pure functions of arrays.

Angles in rad, angular velocities in rad/s, pelvis velocity in m/s, activations 0..1.

Eq. 10 note: as printed, r_sd = exp(+ sample variance of the last N actions) with w_sd = -10, so the
term is a penalty that grows with the variance (its best value, -10, at constant action). We implement
it exactly as printed; `smoothness_reward` returns exp(var), the weight carries the sign.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HumanRewardWeights:
    """Table III human-policy weights and the exponent scales of Eq. 3-6."""

    pos: float = 0.6
    vel: float = 0.05
    pelvis_vel: float = 0.15
    activation: float = 0.2
    k_pos: float = 10.0
    k_vel: float = 0.5
    k_pelvis_vel: float = 50.0
    k_activation: float = 2.0


@dataclass(frozen=True)
class OrthosisRewardWeights:
    """Table III orthosis-policy weights, exponent scales of Eq. 8-9 and the window N of Eq. 10."""

    pos: float = 0.8
    vel: float = 0.2
    smooth: float = -10.0
    k_pos: float = 100.0
    k_vel: float = 2.0
    window: int = 10


def exp_tracking(reference: np.ndarray | float, actual: np.ndarray | float, scale: float) -> float:
    """exp(-scale * sum((reference - actual)^2)) (Eq. 3, 4, 5, 6, 8, 9)."""
    e = np.asarray(reference, dtype=float) - np.asarray(actual, dtype=float)
    return float(np.exp(-scale * np.sum(e * e)))


def human_reward(q_ref, q, qd_ref, qd, pelvis_v_ref: float, pelvis_v: float, act_ref, act,
                 w: HumanRewardWeights = HumanRewardWeights()) -> tuple[float, dict[str, float]]:
    """Eq. 2: weighted sum of joint angle, joint velocity, pelvis speed and activation tracking."""
    terms = {
        "pos": exp_tracking(q_ref, q, w.k_pos),
        "vel": exp_tracking(qd_ref, qd, w.k_vel),
        "pelvis_vel": exp_tracking(pelvis_v_ref, pelvis_v, w.k_pelvis_vel),
        "activation": exp_tracking(act_ref, act, w.k_activation),
    }
    total = w.pos * terms["pos"] + w.vel * terms["vel"] + w.pelvis_vel * terms["pelvis_vel"] + \
        w.activation * terms["activation"]
    return float(total), terms


def smoothness_reward(recent_actions: np.ndarray) -> float:
    """Eq. 10 as printed: exp( sum_j (a_j - mean)^2 / (N - 1) ) over the last N actions (N >= 2)."""
    a = np.asarray(recent_actions, dtype=float).reshape(-1)
    if a.size < 2:
        raise ValueError("Eq. 10 needs at least 2 recent actions (N - 1 > 0)")
    return float(np.exp(np.var(a, ddof=1)))


def orthosis_reward(ankle_ref: float, ankle: float, ankle_v_ref: float, ankle_v: float, recent_actions,
                    w: OrthosisRewardWeights = OrthosisRewardWeights()) -> tuple[float, dict[str, float]]:
    """Eq. 7: w_pos exp(-100 e_q^2) + w_vel exp(-2 e_qd^2) + w_sd exp(var(last N actions))."""
    terms = {
        "pos": exp_tracking(ankle_ref, ankle, w.k_pos),
        "vel": exp_tracking(ankle_v_ref, ankle_v, w.k_vel),
        "smooth": smoothness_reward(recent_actions),
    }
    total = w.pos * terms["pos"] + w.vel * terms["vel"] + w.smooth * terms["smooth"]
    return float(total), terms
