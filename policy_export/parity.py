"""Numerical parity of an exported policy graph: ONNX Runtime vs the torch actor vs onnx.reference.

Observations are drawn inside the training range (the observation space bounds where finite, else
mean +- 3 std of the normalisation, else the nominal walking range of each observation), outside it (some elements 1x..10x the half-width
beyond the range) and far outside (10x..30x), so the clip / saturation paths are covered too.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from policy_export.contract import ObservationSpec

REFERENCE_SAMPLES = 200


@dataclass(frozen=True)
class ParityResult:
    """Max absolute errors of the exported graph (action units) and whether all are within ``tol``."""

    n_samples: int
    n_inside: int
    n_outside: int
    n_far_outside: int
    max_abs_err: float
    max_abs_err_inside: float
    max_abs_err_outside: float
    max_abs_err_batched: float | None
    n_reference: int
    max_abs_err_reference: float
    nonfinite_outputs: int
    tol: float
    passed: bool

    def summary(self) -> str:
        b = "" if self.max_abs_err_batched is None else f", batched vs torch {self.max_abs_err_batched:.3g}"
        return (
            f"ORT vs torch max |err| {self.max_abs_err:.3g} over {self.n_samples} observations "
            f"(inside {self.max_abs_err_inside:.3g}, outside {self.max_abs_err_outside:.3g}{b}); "
            f"onnx.reference vs ORT {self.max_abs_err_reference:.3g} over {self.n_reference}; "
            f"non-finite outputs {self.nonfinite_outputs}; tolerance {self.tol:g}"
        )


def nominal_range(spec: ObservationSpec) -> tuple[float, float]:
    """A plausible walking range for one observation (its training range in the example env)."""
    if spec.unit == "1":
        return 0.0, 1.0
    if spec.unit == "rad":
        return (-0.6, 0.6) if "ankle" in spec.name or "orthosis" in spec.name else (-1.5, 1.5)
    if spec.unit == "rad/s":
        return -10.0, 10.0
    if spec.unit == "m/s":
        return 0.0, 2.5
    if spec.unit == "BW":
        return (0.0, 1.5) if "vertical" in spec.name else (-0.4, 0.4)
    return -1.0, 1.0


def training_range(obs_space, specs: Sequence[ObservationSpec] | None = None, norm_mean=None,
                   norm_std=None) -> tuple[np.ndarray, np.ndarray]:
    """Per-element (low, high) of the training range of observations: the observation space bounds
    where finite; else mean +- 3 std of the normalisation; else the nominal walking range of the
    observation spec (``nominal_range``); else [-1, 1]."""
    n = int(np.prod(obs_space.shape))
    lo = np.asarray(obs_space.low, dtype=np.float64).reshape(n).copy()
    hi = np.asarray(obs_space.high, dtype=np.float64).reshape(n).copy()
    bad = ~(np.isfinite(lo) & np.isfinite(hi) & (np.abs(lo) < 1e6) & (np.abs(hi) < 1e6))
    if norm_mean is not None and norm_std is not None:
        m, s = np.asarray(norm_mean, np.float64), np.asarray(norm_std, np.float64)
        lo[bad], hi[bad] = m[bad] - 3 * s[bad], m[bad] + 3 * s[bad]
    elif specs is not None and len(specs) == n:
        nominal = np.array([nominal_range(s) for s in specs], dtype=np.float64)
        lo[bad], hi[bad] = nominal[bad, 0], nominal[bad, 1]
    else:
        lo[bad], hi[bad] = -1.0, 1.0
    return lo, hi


def sample_observations(lo: np.ndarray, hi: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, int, int]:
    """``n`` float32 observations: half inside [lo, hi], 40 % outside, 10 % far outside.

    Returns (obs [n, dim], n_inside, n_outside); the remainder are far outside.
    """
    rng = np.random.default_rng(seed)
    dim = lo.size
    n_in = n // 2
    n_far = n // 10
    n_out = n - n_in - n_far
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    obs = rng.uniform(lo, hi, size=(n, dim))
    for start, count, (kmin, kmax) in ((n_in, n_out, (1.0, 10.0)), (n_in + n_out, n_far, (10.0, 30.0))):
        block = obs[start:start + count]
        push = rng.random((count, dim)) < 0.5
        push[np.arange(count), rng.integers(0, dim, count)] = True  # at least one element outside
        sign = rng.choice([-1.0, 1.0], size=(count, dim))
        mag = rng.uniform(kmin, kmax, size=(count, dim))
        block[push] = (c + sign * h * mag)[push]
    return obs.astype(np.float32), n_in, n_out


def _ort_session(model_bytes: bytes):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    return ort.InferenceSession(model_bytes, sess_options=so, providers=["CPUExecutionProvider"])


def check_parity(
    fixed_model: bytes,
    batched_model: bytes | None,
    reference: Callable[[np.ndarray], np.ndarray],
    obs_space,
    *,
    specs: Sequence[ObservationSpec] | None = None,
    norm_mean=None,
    norm_std=None,
    n: int = 10_000,
    tol: float = 1e-5,
    seed: int = 0,
    progress: bool = False,
) -> ParityResult:
    """Compare ORT (batch-1 file, one observation per run; and the batched file) with ``reference``
    (the torch actor, [N, dim] -> [N, act]) and ORT with onnx.reference on a spread subset."""
    from onnx import load_from_string
    from onnx.reference import ReferenceEvaluator

    lo, hi = training_range(obs_space, specs, norm_mean, norm_std)
    obs, n_in, n_out = sample_observations(lo, hi, n, seed)
    expected = np.asarray(reference(obs), dtype=np.float32)

    sess = _ort_session(fixed_model)
    in_name, out_name = sess.get_inputs()[0].name, sess.get_outputs()[0].name
    got = np.empty_like(expected)
    rows = range(n)
    if progress:
        from tqdm import tqdm

        rows = tqdm(rows, desc="parity (ORT, batch 1)", unit="obs", leave=False)
    for i in rows:
        got[i] = sess.run([out_name], {in_name: obs[i:i + 1]})[0][0]
    finite = np.isfinite(got).all(axis=1) & np.isfinite(expected).all(axis=1)
    err = np.abs(got.astype(np.float64) - expected.astype(np.float64)).max(axis=1)
    err[~finite] = np.inf

    err_batched = None
    if batched_model is not None:
        bs = _ort_session(batched_model)
        got_b = bs.run([out_name], {in_name: obs})[0]
        err_batched = float(np.abs(got_b.astype(np.float64) - expected).max())
        if not np.isfinite(got_b).all():
            err_batched = float("inf")

    ref_eval = ReferenceEvaluator(load_from_string(fixed_model))
    idx = np.unique(np.linspace(0, n - 1, min(REFERENCE_SAMPLES, n)).astype(int))
    err_ref = 0.0
    for i in idx:
        r = np.asarray(ref_eval.run(None, {in_name: obs[i:i + 1]})[0], dtype=np.float64)
        e = np.abs(r - got[i].astype(np.float64)).max()
        err_ref = max(err_ref, float(e) if np.isfinite(e) else float("inf"))

    max_err = float(err.max())
    passed = (
        max_err <= tol
        and err_ref <= tol
        and (err_batched is None or err_batched <= tol)
        and bool(finite.all())
    )
    return ParityResult(
        n_samples=n,
        n_inside=n_in,
        n_outside=n_out,
        n_far_outside=n - n_in - n_out,
        max_abs_err=max_err,
        max_abs_err_inside=float(err[:n_in].max()),
        max_abs_err_outside=float(err[n_in:].max()),
        max_abs_err_batched=err_batched,
        n_reference=int(idx.size),
        max_abs_err_reference=err_ref,
        nonfinite_outputs=int((~finite).sum()),
        tol=tol,
        passed=passed,
    )
