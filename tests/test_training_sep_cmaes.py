"""training.sep_cmaes: the sep-CMA-ES both Stage-1 teacher tuners use."""

import json

import numpy as np

from training.sep_cmaes import SepCmaEs, initial_state

TARGET = np.array([0.3, -0.5, 0.1, 0.8, -0.2, 0.4])


def _cost(x: np.ndarray) -> float:
    """Ill-conditioned ellipsoid (axis scales 1..6) with its minimum at TARGET."""
    return float(np.sum((np.arange(1, 7) * (x - TARGET)) ** 2))


def _run(es: SepCmaEs, seed: int, gens: range) -> None:
    for gen in gens:
        z, y, x = es.ask(seed, gen)
        es.tell(z, y, [_cost(xi) for xi in x], gen)


def test_minimises_an_ill_conditioned_ellipsoid():
    es = SepCmaEs(6, 10, initial_state(6, 0.2))
    start = _cost(es.m)
    _run(es, 3, range(60))
    assert _cost(es.m) < 1e-4 * start
    assert np.abs(es.m - TARGET).max() < 0.01
    # the diagonal covariance learned the scaling: the long axis (scale 1) wider than the short one (scale 6)
    assert es.C[0] > es.C[5]


def test_resume_from_json_state_draws_what_an_uninterrupted_run_draws():
    whole = SepCmaEs(6, 10, initial_state(6, 0.2))
    _run(whole, 11, range(20))
    first = SepCmaEs(6, 10, initial_state(6, 0.2))
    _run(first, 11, range(8))
    saved = json.loads(json.dumps({**initial_state(6, 0.2), **first.state()}))
    resumed = SepCmaEs(6, 10, saved)
    _run(resumed, 11, range(8, 20))
    assert np.array_equal(resumed.m, whole.m) and resumed.sigma == whole.sigma
    assert np.array_equal(resumed.C, whole.C) and np.array_equal(resumed.ps, whole.ps)


def test_candidates_follow_mean_step_and_covariance():
    st = {**initial_state(3, 0.5), "m": [1.0, 2.0, 3.0], "C": [4.0, 1.0, 0.25]}
    z, y, x = SepCmaEs(3, 8, st).ask(0, 0)
    assert z.shape == y.shape == x.shape == (8, 3)
    assert np.allclose(y, z * np.array([2.0, 1.0, 0.5]))
    assert np.allclose(x, np.array([1.0, 2.0, 3.0]) + 0.5 * y)
