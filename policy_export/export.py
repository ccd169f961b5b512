"""Export the deterministic actor of a stable-baselines3 SAC checkpoint to a contract-carrying ONNX file.

The graph computes, for a raw observation ``obs`` (float32, shape [1, n_obs]):
``clip((obs - mean) / std, -clip, clip)`` (only when a VecNormalize is given), the actor's
``latent_pi`` MLP, ``mu``, ``tanh``, then the rescale to the action space
``low + 0.5 * (a + 1) * (high - low)`` (written as ``a * half_span + centre``). Output: float32 [1, action_size].
``precision="float64"`` (human stage only): the same graph computed in float64 between a Cast of the
float32 input and a Cast of the output back to float32 (I/O and contract unchanged); parity is then
measured against the torch actor run in float64, so ORT, onnx.reference and torch agree to the float32
rounding of the output on every input, also far outside the training range, where float32 sums of
large pre-activations differ by up to ~1e-4 between back ends. The float32 torch actor's distance to
the graph is recorded (``extra.float32_torch_max_abs_err``), not gated.

Export refuses (``ExportError``) unless: the checkpoint is an SB3 SAC model whose spaces match the
stage's canonical layout; ``onnx.checker`` passes; ONNX Runtime agrees with the torch actor on
>= 10 000 random observations inside and outside the training range (max abs error <= tol); and
``onnx.reference.ReferenceEvaluator`` agrees with ONNX Runtime.

torch, stable_baselines3 and onnx are imported inside the functions (this module is importable on a
machine without them; it just cannot export there).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import tempfile
import zipfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from policy_export.contract import (
    DEFAULT_CONTROL_PERIOD_S,
    DEFAULT_INPUT_NAME,
    DEFAULT_OUTPUT_NAME,
    ActionSpec,
    ModelVariant,
    ObservationSpec,
    ObsNormalization,
    PolicyContract,
    canonical_action,
    canonical_observations,
)
from policy_export.parity import ParityResult, check_parity

OPSET = 17
PARITY_SAMPLES = 10_000
PARITY_TOL = 1e-5
DEFAULT_SEVERITY_PCT = 87.5
PRECISIONS = ("float32", "float64")


class ExportError(RuntimeError):
    """The checkpoint cannot be exported, or the exported graph failed a check (nothing is written)."""


@dataclass(frozen=True)
class ExportReport:
    """What an export produced and proved. Written beside the artifact as ``<stem>.json``."""

    artifact: str
    sha256: str
    size_bytes: int
    batched_artifact: str | None
    batched_sha256: str | None
    source_checkpoint: str
    parity: ParityResult
    checker: str
    opset: int
    exported_utc: str
    contract: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["parity"] = asdict(self.parity)
        return d


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@dataclass(frozen=True)
class _Normalizer:
    mean: np.ndarray  # float32 [n]
    std: np.ndarray  # float32 [n], sqrt(var + eps)
    clip: float


def _load_vecnormalize(vecnormalize: Any, n_obs: int) -> _Normalizer | None:
    """Statistics of an SB3 VecNormalize (object or the path it was saved to); None if it does not
    normalise observations. The pickle is trusted dev-side input (never loaded on the device)."""
    if vecnormalize is None:
        return None
    vn = vecnormalize
    if isinstance(vecnormalize, (str, os.PathLike)):
        import pickle

        p = Path(vecnormalize)
        if not p.is_file():
            raise ExportError(f"VecNormalize file {p} not found; pass the file saved by VecNormalize.save()")
        try:
            with p.open("rb") as f:
                vn = pickle.load(f)
        except Exception as e:
            raise ExportError(f"cannot read VecNormalize file {p}: {e}") from e
    if not hasattr(vn, "obs_rms") or not hasattr(vn, "clip_obs"):
        raise ExportError(f"{vecnormalize!r} is not an SB3 VecNormalize (no obs_rms / clip_obs)")
    if not getattr(vn, "norm_obs", True):
        return None
    rms = vn.obs_rms
    if isinstance(rms, dict):
        raise ExportError("dict observation spaces are not supported; the policy takes one flat Box")
    mean = np.asarray(rms.mean, dtype=np.float64).reshape(-1)
    std = np.sqrt(np.asarray(rms.var, dtype=np.float64).reshape(-1) + float(vn.epsilon))
    if mean.shape != (n_obs,):
        raise ExportError(f"VecNormalize has statistics for {mean.size} observations, the model takes {n_obs}")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
        raise ExportError("VecNormalize statistics contain non-finite or zero values; retrain or refit them")
    return _Normalizer(mean.astype(np.float32), std.astype(np.float32), float(vn.clip_obs))


def _load_sac(checkpoint: Path):
    from stable_baselines3 import SAC

    if not checkpoint.is_file():
        raise ExportError(f"checkpoint {checkpoint} not found; pass the .zip written by SAC.save()")
    if not zipfile.is_zipfile(checkpoint):
        raise ExportError(f"checkpoint {checkpoint} is not a zip archive; pass the .zip written by SAC.save()")
    try:
        # the schedules are cloudpickled closures; they are not needed to export and may not unpickle
        model = SAC.load(checkpoint, device="cpu",
                         custom_objects={"learning_rate": 0.0, "lr_schedule": lambda _: 0.0})
    except Exception as e:
        raise ExportError(f"cannot load {checkpoint} as a stable-baselines3 SAC model: {e}") from e
    return model


class _ActorGraph:
    """Builds the torch module that is exported (created lazily so torch is imported only here)."""

    @staticmethod
    def build(policy, low: np.ndarray, high: np.ndarray, norm: _Normalizer | None, precision: str = "float32"):
        import copy

        import torch
        from stable_baselines3.common.torch_layers import FlattenExtractor

        # a flatten of a [batch, n] Box observation is the identity: leave it out of the graph
        flat_box = isinstance(policy.actor.features_extractor, FlattenExtractor) and len(
            policy.observation_space.shape) == 1

        wide = precision == "float64"
        dt = torch.float64 if wide else torch.float32

        class DeterministicActor(torch.nn.Module):
            def __init__(self) -> None:
                super().__init__()
                # float64: a double copy (the SB3 model itself stays float32 for its own predict)
                self.actor = copy.deepcopy(policy.actor).double() if wide else policy.actor
                # low + 0.5 * (a + 1) * (high - low) == a * half_span + centre: one Mul, one Add
                self.register_buffer("centre", torch.as_tensor(0.5 * (low + high), dtype=dt).reshape(1, -1))
                self.register_buffer("half_span", torch.as_tensor(0.5 * (high - low), dtype=dt).reshape(1, -1))
                self.normalize = norm is not None
                if norm is not None:
                    self.register_buffer("mean", torch.as_tensor(norm.mean).reshape(1, -1).to(dt))
                    self.register_buffer("std", torch.as_tensor(norm.std).reshape(1, -1).to(dt))
                    self.clip = float(norm.clip)

            def forward(self, obs: torch.Tensor) -> torch.Tensor:
                x = obs.to(dt) if wide else obs
                if self.normalize:
                    x = torch.clamp((x - self.mean) / self.std, -self.clip, self.clip)
                if not flat_box:
                    # SB3's extract_features casts to float32 (preprocess_obs): call the extractor itself
                    x = (self.actor.features_extractor(x) if wide
                         else self.actor.extract_features(x, self.actor.features_extractor))
                squashed = torch.tanh(self.actor.mu(self.actor.latent_pi(x)))
                out = squashed * self.half_span + self.centre
                return out.to(torch.float32) if wide else out

        return DeterministicActor().eval()


def _torch_onnx_bytes(module, n_obs: int, input_name: str, output_name: str, batched: bool) -> bytes:
    import warnings

    import torch

    dummy = torch.zeros(1, n_obs, dtype=torch.float32)
    with tempfile.TemporaryDirectory() as td:
        f = Path(td) / "actor.onnx"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                module,
                (dummy,),
                str(f),
                input_names=[input_name],
                output_names=[output_name],
                opset_version=OPSET,
                dynamo=False,
                do_constant_folding=True,
                dynamic_axes={input_name: {0: "batch"}, output_name: {0: "batch"}} if batched else None,
            )
        return f.read_bytes()


def _library_versions() -> dict[str, str]:
    import importlib.metadata as md

    versions = {"python": platform.python_version()}
    for pkg in ("torch", "stable-baselines3", "gymnasium", "onnx", "onnxruntime", "numpy", "afo-controller"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return versions


def _finish_model(raw: bytes, contract: PolicyContract, untrained: bool) -> bytes:
    """Attach the contract metadata, run the checker, return the serialised model."""
    import onnx

    model = onnx.load_from_string(raw)
    del model.metadata_props[:]
    for k, v in contract.to_metadata().items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    model.producer_name = "afo-controller policy_export"
    model.producer_version = contract.library_versions.get("afo-controller", "0")
    model.doc_string = (
        f"AFO {contract.stage} policy{' (UNTRAINED example)' if untrained else ''}: "
        f"{len(contract.observations)} observations -> {contract.action.size} x {contract.action.name}"
    )
    opsets = {o.domain: o.version for o in model.opset_import}
    if opsets.get("", opsets.get("ai.onnx")) != OPSET:
        raise ExportError(f"exporter produced opset {opsets}, expected {OPSET}")
    try:
        onnx.checker.check_model(model, full_check=True)
    except Exception as e:
        raise ExportError(f"onnx.checker rejected the exported graph: {e}") from e
    return model.SerializeToString()


def export_sac(
    checkpoint: str | Path,
    out: str | Path,
    *,
    stage: str = "orthosis",
    severity: float | None = None,
    muscle: str = "soleus_r",
    control_period_s: float = DEFAULT_CONTROL_PERIOD_S,
    vecnormalize: Any = None,
    training_config: str | Path | None = None,
    observations: Sequence[ObservationSpec] | None = None,
    batched: bool = False,
    parity_samples: int = PARITY_SAMPLES,
    tol: float = PARITY_TOL,
    seed: int = 0,
    untrained: bool = False,
    extra: dict[str, Any] | None = None,
    progress: bool = False,
    precision: str = "float32",
) -> ExportReport:
    """Export the SAC checkpoint ``checkpoint`` (SB3 .zip) to ``out`` (.onnx) plus ``<out stem>.json``.

    ``severity``: percent of ``muscle`` force removed in the model variant the policy was trained on
    (orthosis stage, default 87.5 = the paper's moderate case; the human stage is the healthy model,
    severity 0 or None). ``control_period_s``: policy
    period of the training env (s). ``vecnormalize``: VecNormalize object or file (baked into the
    graph). ``training_config``: the training YAML; its sha256 goes into the contract (if None, the
    sha256 of the checkpoint's ``data`` member, which holds SB3's hyperparameters, is used and marked
    so in ``extra.training_config_source``). ``batched``: also write ``<stem>.batch.onnx`` with a dynamic
    batch dimension. ``precision``: "float32" (default) or "float64" (human stage only: the graph
    computes in double between float32 I/O, parity against the torch actor in double; see the module
    doc). Raises ExportError and writes nothing if any check fails.
    """
    import torch

    checkpoint, out = Path(checkpoint), Path(out)
    if precision not in PRECISIONS:
        raise ExportError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "float64" and stage != "human":
        raise ExportError(
            "precision float64 is for the human stage only (hil_sim runs pi_human); the device's orthosis "
            "policies stay float32, the precision bench.inference times; export them with --precision float32"
        )
    if parity_samples < 10_000:
        raise ExportError(f"parity_samples must be >= 10000 (got {parity_samples}); the contract requires it")
    obs_specs = tuple(observations) if observations is not None else canonical_observations(stage)
    action_spec: ActionSpec = canonical_action(stage)
    if stage == "human":
        if severity not in (0, 0.0, None):
            raise ExportError("the human stage is the healthy model: pass --severity 0 (or leave it out)")
        variant = ModelVariant(muscle="soleus_r", strength_pct=100.0, soleus_weakness_pct=0.0)
    else:
        severity = DEFAULT_SEVERITY_PCT if severity is None else severity
        if not 0.0 <= float(severity) < 100.0:
            raise ExportError(f"--severity must be the percent of force removed, in [0, 100), got {severity}")
        weak = float(severity) if muscle == "soleus_r" else 0.0
        variant = ModelVariant(muscle=muscle, strength_pct=100.0 - float(severity), soleus_weakness_pct=weak)

    model = _load_sac(checkpoint)
    n_obs = len(obs_specs)
    obs_space, act_space = model.observation_space, model.action_space
    if getattr(obs_space, "shape", None) != (n_obs,):
        raise ExportError(
            f"the model's observation space has shape {getattr(obs_space, 'shape', None)}, but a {stage} "
            f"policy takes {n_obs} observations in the order {[o.name for o in obs_specs]}; "
            "train on the canonical layout from policy_export.contract"
        )
    a_low = np.asarray(getattr(act_space, "low", []), dtype=np.float64).reshape(-1)
    a_high = np.asarray(getattr(act_space, "high", []), dtype=np.float64).reshape(-1)
    if a_low.shape != (action_spec.size,):
        raise ExportError(
            f"the model's action space has shape {getattr(act_space, 'shape', None)}, a {stage} policy "
            f"outputs {action_spec.size} x {action_spec.name}"
        )
    if not (np.allclose(a_low, action_spec.low) and np.allclose(a_high, action_spec.high)):
        raise ExportError(
            f"the model's action space is [{a_low.tolist()}, {a_high.tolist()}], the contract requires "
            f"[{list(action_spec.low)}, {list(action_spec.high)}] ({action_spec.meaning}); train with "
            "gymnasium.spaces.Box(0, 1) actions (SB3 rescales internally)"
        )
    norm = _load_vecnormalize(vecnormalize, n_obs)

    ckpt_bytes = checkpoint.read_bytes()
    extra = dict(extra or {})
    extra["untrained"] = bool(untrained)
    extra["net_arch_pi"] = [m.out_features for m in model.policy.actor.latent_pi if hasattr(m, "out_features")]
    if precision != "float32":
        extra["precision"] = precision
    if training_config is not None:
        tc = Path(training_config)
        if not tc.is_file():
            raise ExportError(f"training config {tc} not found")
        config_sha = sha256_bytes(tc.read_bytes())
        extra["training_config_source"] = tc.name
    else:
        with zipfile.ZipFile(checkpoint) as z:
            config_sha = sha256_bytes(z.read("data")) if "data" in z.namelist() else sha256_bytes(ckpt_bytes)
        extra["training_config_source"] = "sb3-checkpoint-data"
    contract = PolicyContract(
        stage=stage,
        observations=obs_specs,
        action=action_spec,
        control_period_s=float(control_period_s),
        model_variant=variant,
        training_config_sha256=config_sha,
        source_checkpoint_sha256=sha256_bytes(ckpt_bytes),
        library_versions=_library_versions(),
        obs_normalization=None if norm is None else ObsNormalization(
            mean=tuple(float(x) for x in norm.mean), std=tuple(float(x) for x in norm.std),
            clip=norm.clip, in_graph=True,
        ),
        input_name=DEFAULT_INPUT_NAME,
        output_name=DEFAULT_OUTPUT_NAME,
        extra=extra,
    )

    torch.set_num_threads(1)
    module = _ActorGraph.build(model.policy, a_low, a_high, norm, precision)

    def reference32(obs: np.ndarray) -> np.ndarray:
        """SB3's own deterministic prediction on (normalised) observations: the torch actor."""
        x = obs
        if norm is not None:
            x = np.clip((obs.astype(np.float64) - norm.mean) / norm.std, -norm.clip, norm.clip).astype(np.float32)
        act, _ = model.predict(x, deterministic=True)
        return np.asarray(act, dtype=np.float32).reshape(len(obs), -1)

    def reference64(obs: np.ndarray) -> np.ndarray:
        """The torch actor's weights run in float64 (its own modules, SB3's squash and rescale)."""
        actor = module.actor
        x = torch.as_tensor(np.asarray(obs, dtype=np.float64))
        if norm is not None:
            x = torch.clamp((x - torch.as_tensor(norm.mean, dtype=torch.float64))
                            / torch.as_tensor(norm.std, dtype=torch.float64), -norm.clip, norm.clip)
        with torch.no_grad():
            a = torch.tanh(actor.mu(actor.latent_pi(actor.features_extractor(x))))   # (no float32 preprocess)
        return (a_low + 0.5 * (a.numpy() + 1.0) * (a_high - a_low)).reshape(len(obs), -1)

    reference = reference64 if precision == "float64" else reference32
    if precision == "float64":
        # the float32 torch actor (what trained) vs the float64 graph on the parity sample: a record, not a gate
        from policy_export.parity import sample_observations, training_range

        lo, hi = training_range(obs_space, obs_specs, None if norm is None else norm.mean,
                                None if norm is None else norm.std)
        o, n_in, _ = sample_observations(lo, hi, parity_samples, seed)
        d = np.abs(reference32(o).astype(np.float64) - reference64(o)).max(axis=1)
        contract = dataclasses.replace(contract, extra={
            **contract.extra, "float32_torch_max_abs_err": float(d.max()),
            "float32_torch_max_abs_err_inside": float(d[:n_in].max())})

    with torch.no_grad():
        fixed = _finish_model(_torch_onnx_bytes(module, n_obs, contract.input_name, contract.output_name, False),
                              contract, untrained)
        batch = None
        if batched:
            batch = _finish_model(
                _torch_onnx_bytes(module, n_obs, contract.input_name, contract.output_name, True), contract, untrained
            )

    parity = check_parity(
        fixed, batch, reference, obs_space, specs=obs_specs, norm_mean=None if norm is None else norm.mean,
        norm_std=None if norm is None else norm.std, n=parity_samples, tol=tol, seed=seed, progress=progress,
    )
    if not parity.passed:
        raise ExportError(f"parity check failed, nothing written: {parity.summary()}")

    out.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(out, fixed)
    batch_path = None
    if batch is not None:
        batch_path = out.with_name(out.stem + ".batch.onnx")
        _atomic_write(batch_path, batch)
    report = ExportReport(
        artifact=out.name,
        sha256=sha256_bytes(fixed),
        size_bytes=len(fixed),
        batched_artifact=None if batch_path is None else batch_path.name,
        batched_sha256=None if batch is None else sha256_bytes(batch),
        source_checkpoint=checkpoint.name,
        parity=parity,
        checker="onnx.checker.check_model(full_check=True) passed",
        opset=OPSET,
        exported_utc=datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        contract=contract.to_dict(),
    )
    _atomic_write(out.with_suffix(".json"), (json.dumps(report.to_dict(), indent=2, sort_keys=True) + "\n").encode())
    return report


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)
