"""Dev-side verification of a policy artifact file: what ``afo-export verify OUT.onnx`` runs.

Checks, in order: the device runner accepts it (readable ONNX, valid contract, graph I/O matching the
contract, finite in-range output; against ``expected`` if given), ``onnx.checker`` passes, the
opset is 17, ``onnx.reference`` agrees with ONNX Runtime on random observations (nominal walking
range of each observation, and 3x beyond), and, when a ``<stem>.json`` sidecar report exists, its
sha256 matches the file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from device.policy import ExpectedContract, PolicyError, PolicyRunner
from policy_export.export import OPSET

VERIFY_SAMPLES = 300
VERIFY_TOL = 1e-5


class VerifyError(RuntimeError):
    """The artifact failed a verification check (the message says which and what to do)."""


def verify_artifact(path: str | Path, expected: ExpectedContract | None = None, *, n: int = VERIFY_SAMPLES,
                    tol: float = VERIFY_TOL, seed: int = 0) -> dict[str, Any]:
    """Verify the artifact at ``path``; return a summary dict, raise VerifyError on any failure."""
    import onnx
    from onnx.reference import ReferenceEvaluator

    from policy_export.parity import nominal_range

    path = Path(path)
    try:
        runner = PolicyRunner.load(path, expected)
    except PolicyError as e:
        raise VerifyError(str(e)) from e
    model = onnx.load(str(path))
    try:
        onnx.checker.check_model(model, full_check=True)
    except Exception as e:
        raise VerifyError(f"{path}: onnx.checker rejects the model: {e}") from e
    opset = {o.domain: o.version for o in model.opset_import}.get("", None)
    if opset != OPSET:
        raise VerifyError(f"{path}: opset {opset}, the contract requires {OPSET}; re-export with afo-export")

    c = runner.contract
    lo = np.array([nominal_range(o)[0] for o in c.observations])
    hi = np.array([nominal_range(o)[1] for o in c.observations])
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    rng = np.random.default_rng(seed)
    obs = (mid + half * rng.uniform(-3.0, 3.0, size=(n, lo.size))).astype(np.float32)
    obs[: n // 2] = rng.uniform(lo, hi, size=(n // 2, lo.size)).astype(np.float32)
    ref = ReferenceEvaluator(model)
    err = 0.0
    for x in obs:
        a = runner.run(x)
        r = np.asarray(ref.run(None, {c.input_name: x.reshape(1, -1)})[0], dtype=np.float32).reshape(-1)
        err = max(err, float(np.abs(a.astype(np.float64) - r).max()))
    if not err <= tol:
        raise VerifyError(f"{path}: onnx.reference and ONNX Runtime differ by {err:.3g} > {tol:g}; re-export it")

    sidecar = path.with_suffix(".json")
    sidecar_status = "absent"
    if sidecar.is_file():
        try:
            rep = json.loads(sidecar.read_text())
        except ValueError as e:
            raise VerifyError(f"sidecar report {sidecar} is not valid JSON: {e}") from e
        if rep.get("sha256") != runner.sha256:
            raise VerifyError(
                f"sidecar report {sidecar} is for sha256 {rep.get('sha256')}, the file has {runner.sha256}: "
                "the artifact and its report do not belong together; re-export"
            )
        sidecar_status = "sha256 matches"
    summary = runner.describe()
    summary.update({
        "ok": True,
        "opset": opset,
        "checker": "passed",
        "reference_vs_ort_max_abs_err": err,
        "reference_samples": n,
        "sidecar": sidecar_status,
    })
    return summary
