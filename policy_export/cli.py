"""``afo-export``: export an SB3 SAC checkpoint to a policy artifact, verify one, or make an example.

    afo-export SB3_ZIP -o OUT.onnx [--stage orthosis|human] [--severity 87.5] [--muscle soleus_r]
               [--control-period 0.005] [--vecnormalize VECNORM.pkl] [--training-config CFG.yaml]
               [--batched] [--seed 0] [--parity-samples 10000] [--tol 1e-5] [--precision float32|float64]
    afo-export verify OUT.onnx [--stage S] [--control-period T] [--period-tol 0.05] [--sha256 HEX]
               [--severity W]
    afo-export example -o OUT.onnx [--stage orthosis|human] [--seed 0] [--severity 87.5] [--batched]

Each prints one JSON summary line on success (exit 0); on failure a message on stderr (exit 1; 2 for
bad usage).
"""

from __future__ import annotations

import argparse
import json
import sys

from policy_export.contract import DEFAULT_CONTROL_PERIOD_S, STAGES


def _export_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="afo-export", description="Export an SB3 SAC checkpoint to ONNX.")
    p.add_argument("checkpoint", metavar="SB3_ZIP", help="checkpoint .zip written by SAC.save()")
    p.add_argument("-o", "--out", required=True, metavar="OUT.onnx", help="artifact to write")
    p.add_argument("--stage", choices=STAGES, default="orthosis")
    p.add_argument("--severity", type=float, default=None,
                   help="percent of the muscle's force removed in the training model (orthosis default 87.5)")
    p.add_argument("--muscle", default="soleus_r", help="weakened muscle (default soleus_r)")
    p.add_argument("--control-period", type=float, default=DEFAULT_CONTROL_PERIOD_S,
                   help=f"policy period of the training env, s (default {DEFAULT_CONTROL_PERIOD_S})")
    p.add_argument("--vecnormalize", default=None, help="VecNormalize file saved beside the checkpoint")
    p.add_argument("--training-config", default=None, help="training YAML (its sha256 goes in the contract)")
    p.add_argument("--batched", action="store_true", help="also write OUT.batch.onnx (dynamic batch)")
    p.add_argument("--seed", type=int, default=0, help="seed of the parity observations")
    p.add_argument("--parity-samples", type=int, default=10_000)
    p.add_argument("--tol", type=float, default=1e-5, help="max abs action error allowed in parity")
    p.add_argument("--precision", choices=("float32", "float64"), default="float32",
                   help="arithmetic of the graph (I/O stay float32); float64: human stage only, parity "
                        "against the torch actor in float64")
    return p


def _verify_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="afo-export verify", description="Verify a policy artifact.")
    p.add_argument("artifact", metavar="OUT.onnx")
    p.add_argument("--stage", choices=STAGES, default=None, help="require this stage (and its canonical layout)")
    p.add_argument("--control-period", type=float, default=None, help="require this policy period, s")
    p.add_argument("--period-tol", type=float, default=0.05, help="relative tolerance on the period")
    p.add_argument("--sha256", default=None, help="require this file sha256")
    p.add_argument("--severity", type=float, default=None, help="require this soleus weakness, percent")
    return p


def _example_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="afo-export example",
                                description="Write an UNTRAINED example artifact (real SAC, 0 steps).")
    p.add_argument("-o", "--out", required=True, metavar="OUT.onnx")
    p.add_argument("--stage", choices=STAGES, default="orthosis")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--severity", type=float, default=87.5)
    p.add_argument("--control-period", type=float, default=DEFAULT_CONTROL_PERIOD_S)
    p.add_argument("--batched", action="store_true")
    return p


def _fail(msg: str) -> int:
    print(f"afo-export: error: {msg}", file=sys.stderr)
    return 1


def _report_line(report) -> str:
    return json.dumps({
        "ok": True, "artifact": report.artifact, "sha256": report.sha256, "size_bytes": report.size_bytes,
        "batched_artifact": report.batched_artifact, "stage": report.contract["stage"],
        "soleus_weakness_pct": report.contract["model_variant"]["soleus_weakness_pct"],
        "parity_max_abs_err": report.parity.max_abs_err,
        "reference_max_abs_err": report.parity.max_abs_err_reference, "parity_samples": report.parity.n_samples,
    })


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "verify":
        return _verify(_verify_parser().parse_args(argv[1:]))
    if argv and argv[0] == "example":
        return _example(_example_parser().parse_args(argv[1:]))
    return _export(_export_parser().parse_args(argv))


def _export(a: argparse.Namespace) -> int:
    from policy_export.contract import ContractError
    from policy_export.export import ExportError, export_sac

    try:
        report = export_sac(
            a.checkpoint, a.out, stage=a.stage, severity=a.severity, muscle=a.muscle,
            control_period_s=a.control_period, vecnormalize=a.vecnormalize, training_config=a.training_config,
            batched=a.batched, parity_samples=a.parity_samples, tol=a.tol, seed=a.seed, progress=True,
            precision=a.precision,
        )
    except (ExportError, ContractError) as e:
        return _fail(str(e))
    print(_report_line(report))
    return 0


def _verify(a: argparse.Namespace) -> int:
    from device.policy import ExpectedContract
    from policy_export.contract import canonical_action, canonical_observations
    from policy_export.verify import VerifyError, verify_artifact

    expected = None
    if any(v is not None for v in (a.stage, a.control_period, a.sha256, a.severity)):
        stage = a.stage or "orthosis"
        try:
            expected = ExpectedContract(
                stage=stage,
                observations=tuple(o.name for o in canonical_observations(stage)),
                control_period_s=a.control_period if a.control_period is not None else DEFAULT_CONTROL_PERIOD_S,
                period_rel_tol=a.period_tol,
                action_size=canonical_action(stage).size,
                sha256=a.sha256,
                soleus_weakness_pct=a.severity,
            )
        except ValueError as e:
            print(f"afo-export verify: error: {e}", file=sys.stderr)
            return 2
    try:
        summary = verify_artifact(a.artifact, expected)
    except VerifyError as e:
        return _fail(str(e))
    print(json.dumps(summary))
    return 0


def _example(a: argparse.Namespace) -> int:
    from policy_export.example import generate_example_artifact
    from policy_export.export import ExportError

    try:
        report = generate_example_artifact(a.out, a.stage, seed=a.seed, severity=a.severity,
                                           control_period_s=a.control_period, batched=a.batched)
    except ExportError as e:
        return _fail(str(e))
    print(_report_line(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
