"""training.rewards against hand-computed values (Eq. 2-10, Table III)."""

import math

import numpy as np
import pytest

from training.rewards import (
    HumanRewardWeights,
    OrthosisRewardWeights,
    exp_tracking,
    human_reward,
    orthosis_reward,
    smoothness_reward,
)


def test_table_iii_weights_and_scales():
    h, o = HumanRewardWeights(), OrthosisRewardWeights()
    assert (h.pos, h.vel, h.pelvis_vel, h.activation) == (0.6, 0.05, 0.15, 0.2)
    assert (h.k_pos, h.k_vel, h.k_pelvis_vel, h.k_activation) == (10, 0.5, 50, 2)
    assert (o.pos, o.vel, o.smooth, o.k_pos, o.k_vel, o.window) == (0.8, 0.2, -10, 100, 2, 10)


def test_human_reward_hand_computed():
    q_ref, q = np.array([0.1, -0.2]), np.array([0.0, -0.1])          # errors 0.1, -0.1 -> sum sq 0.02
    qd_ref, qd = np.array([1.0, 0.0]), np.array([0.0, 1.0])          # sum sq 2
    a_ref, a = np.zeros(18), np.full(18, 0.1)                         # sum sq 0.18
    total, t = human_reward(q_ref, q, qd_ref, qd, 1.3, 1.2, a_ref, a)
    assert t["pos"] == pytest.approx(math.exp(-10 * 0.02))
    assert t["vel"] == pytest.approx(math.exp(-0.5 * 2.0))
    assert t["pelvis_vel"] == pytest.approx(math.exp(-50 * 0.01))
    assert t["activation"] == pytest.approx(math.exp(-2 * 0.18))
    expected = 0.6 * math.exp(-0.2) + 0.05 * math.exp(-1.0) + 0.15 * math.exp(-0.5) + 0.2 * math.exp(-0.36)
    assert total == pytest.approx(expected, rel=1e-12)
    perfect, _ = human_reward(q, q, qd, qd, 1.2, 1.2, a, a)
    assert perfect == pytest.approx(1.0)


def test_eq10_variance_term_as_printed():
    acts = np.array([0.0, 1.0] * 5)                   # N = 10, mean 0.5, sum sq dev = 10 * 0.25 = 2.5
    assert smoothness_reward(acts) == pytest.approx(math.exp(2.5 / 9.0))
    assert smoothness_reward(np.full(10, 0.7)) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        smoothness_reward(np.array([0.3]))


def test_orthosis_reward_hand_computed_and_penalises_jitter():
    acts = np.array([0.0, 1.0] * 5)
    total, t = orthosis_reward(0.10, 0.05, 1.0, 0.5, acts)
    assert t["pos"] == pytest.approx(math.exp(-100 * 0.0025))
    assert t["vel"] == pytest.approx(math.exp(-2 * 0.25))
    expected = 0.8 * math.exp(-0.25) + 0.2 * math.exp(-0.5) - 10 * math.exp(2.5 / 9.0)
    assert total == pytest.approx(expected, rel=1e-12)
    smooth_total, _ = orthosis_reward(0.10, 0.05, 1.0, 0.5, np.full(10, 0.5))
    assert smooth_total > total                       # w_sd = -10: more variance, lower reward
    best, _ = orthosis_reward(0.1, 0.1, 0.0, 0.0, np.zeros(10))
    assert best == pytest.approx(1.0 - 10.0)


def test_exp_tracking_scalar_and_vector():
    assert exp_tracking(1.0, 1.0, 5.0) == 1.0
    assert exp_tracking([1.0, 2.0], [0.0, 0.0], 0.1) == pytest.approx(math.exp(-0.5))
