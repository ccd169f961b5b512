"""The policy artifact contract: what an ONNX policy file promises about its inputs and outputs.

Torch-free and onnx-free on purpose: the device imports this module (it has numpy and onnxruntime
only). The contract travels in the ONNX ``metadata_props``:

* ``afo_contract``: the whole :class:`PolicyContract` as JSON (see ``to_metadata``),
* ``stage``: ``human`` or ``orthosis`` (flat copy, for quick inspection),
* ``soleus_weakness_pct``: the right-soleus weakness the policy was trained for, percent of the
  healthy maximum isometric force that was removed (flat copy; ``0`` for the healthy human stage).

Reading metadata validates every field; a bad field raises :class:`ContractError` naming it.

Canonical observation layouts (the order is part of the contract):

* :data:`ORTHOSIS_OBSERVATIONS` (8, Stage 2 / the device): right ankle angle and velocity, orthosis
  angle and velocity, right and left GRF (vertical, horizontal) in body weights.
* :data:`HUMAN_OBSERVATIONS` (37, Stage 1 / the HIL human): 18 muscle activations, 7 sagittal angles
  (pelvis tilt, right hip/knee/ankle, left hip/knee/ankle), the same 7 angular velocities, the pelvis
  forward velocity, and the 4 GRF components (right vertical, right horizontal, left vertical, left
  horizontal). 18 + 7 + 7 + 1 + 4 = 37.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

CONTRACT_VERSION = 1
METADATA_KEY = "afo_contract"
STAGES = ("human", "orthosis")
DEFAULT_CONTROL_PERIOD_S = 0.005
"""Control period the paper trains both stages at (s)."""
DEFAULT_INPUT_NAME = "observation"
DEFAULT_OUTPUT_NAME = "action"

_SHA256_RE = re.compile(r"^[0-9a-f]{64}$")


class ContractError(ValueError):
    """A policy contract (or its metadata) is missing a field or holds an invalid value."""

    def __init__(self, field_name: str, problem: str):
        self.field = field_name
        super().__init__(f"policy contract field '{field_name}': {problem}")


@dataclass(frozen=True)
class ObservationSpec:
    """One observation element: its name, SI-ish unit, reference frame / sign convention."""

    name: str
    unit: str
    frame: str
    description: str


@dataclass(frozen=True)
class ObsNormalization:
    """Observation normalisation ``clip((obs - mean) / std, -clip, clip)``.

    ``in_graph`` true means the ONNX graph already contains it and the caller feeds raw
    observations; false means the caller must apply it before running the graph.
    """

    mean: tuple[float, ...]
    std: tuple[float, ...]
    clip: float
    in_graph: bool = True


@dataclass(frozen=True)
class ActionSpec:
    """The policy output: ``size`` values in ``[low[i], high[i]]``.

    ``element_names`` names each element (for the human stage: the 18 muscles in model order).
    """

    name: str
    size: int
    low: tuple[float, ...]
    high: tuple[float, ...]
    meaning: str
    element_names: tuple[str, ...] = ()


@dataclass(frozen=True)
class ModelVariant:
    """Which human model the policy was trained on.

    ``strength_pct``: percent of the healthy maximum isometric force ``muscle`` keeps.
    ``soleus_weakness_pct``: percent of the right soleus force removed (100 - strength for
    ``soleus_r``; 0 when the soleus is healthy).
    """

    muscle: str
    strength_pct: float
    soleus_weakness_pct: float


@dataclass(frozen=True)
class PolicyContract:
    """Everything a runner needs to feed a policy artifact correctly and to interpret its output."""

    stage: str
    observations: tuple[ObservationSpec, ...]
    action: ActionSpec
    control_period_s: float
    model_variant: ModelVariant
    training_config_sha256: str
    source_checkpoint_sha256: str
    library_versions: Mapping[str, str]
    obs_normalization: ObsNormalization | None = None
    input_name: str = DEFAULT_INPUT_NAME
    output_name: str = DEFAULT_OUTPUT_NAME
    contract_version: int = CONTRACT_VERSION
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def observation_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.observations)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["observations"] = [asdict(o) for o in self.observations]
        d["library_versions"] = dict(self.library_versions)
        d["extra"] = dict(self.extra)
        for key in ("low", "high", "element_names"):
            d["action"][key] = list(d["action"][key])
        if self.obs_normalization is not None:
            d["obs_normalization"]["mean"] = list(self.obs_normalization.mean)
            d["obs_normalization"]["std"] = list(self.obs_normalization.std)
        return d

    def to_metadata(self) -> dict[str, str]:
        """The ONNX ``metadata_props`` entries (all strings) that carry this contract."""
        return {
            METADATA_KEY: json.dumps(self.to_dict(), sort_keys=True, allow_nan=False),
            "stage": self.stage,
            "soleus_weakness_pct": repr(float(self.model_variant.soleus_weakness_pct)),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PolicyContract:
        """Build and validate a contract from its JSON dictionary."""
        if not isinstance(d, Mapping):
            raise ContractError(METADATA_KEY, "must be a JSON object")
        version = _req(d, "contract_version")
        if not isinstance(version, int) or isinstance(version, bool):
            raise ContractError("contract_version", f"must be an integer, got {version!r}")
        if version != CONTRACT_VERSION:
            raise ContractError(
                "contract_version",
                f"artifact has version {version}, this software reads version {CONTRACT_VERSION}; "
                "re-export the policy with this version of afo-export",
            )
        obs_raw = _req(d, "observations")
        if not isinstance(obs_raw, list):
            raise ContractError("observations", "must be a list of {name, unit, frame, description}")
        observations = tuple(_obs_spec(i, o) for i, o in enumerate(obs_raw))
        action = _action_spec(_req(d, "action"))
        variant = _variant(_req(d, "model_variant"))
        norm_raw = _req(d, "obs_normalization")
        norm = None if norm_raw is None else _normalization(norm_raw)
        libs = _req(d, "library_versions")
        if not isinstance(libs, Mapping):
            raise ContractError("library_versions", "must be an object {package: version}")
        extra = d.get("extra", {})
        if not isinstance(extra, Mapping):
            raise ContractError("extra", "must be an object")
        period = _req(d, "control_period_s")
        return cls(
            stage=_req(d, "stage"),
            observations=observations,
            action=action,
            control_period_s=_number("control_period_s", period),
            model_variant=variant,
            training_config_sha256=_req(d, "training_config_sha256"),
            source_checkpoint_sha256=_req(d, "source_checkpoint_sha256"),
            library_versions=dict(libs),
            obs_normalization=norm,
            input_name=_req(d, "input_name"),
            output_name=_req(d, "output_name"),
            contract_version=version,
            extra=dict(extra),
        )

    @classmethod
    def from_metadata(cls, metadata: Mapping[str, str]) -> PolicyContract:
        """Read and validate the contract from ONNX metadata (``custom_metadata_map`` on the device)."""
        if METADATA_KEY not in metadata:
            raise ContractError(
                METADATA_KEY,
                "missing from the model metadata: this ONNX file was not exported by afo-export "
                "(export the SB3 checkpoint with `afo-export SB3_ZIP -o OUT.onnx`)",
            )
        try:
            d = json.loads(metadata[METADATA_KEY])
        except (TypeError, ValueError) as e:
            raise ContractError(METADATA_KEY, f"is not valid JSON ({e}); re-export the policy") from e
        contract = cls.from_dict(d)
        for key in ("stage", "soleus_weakness_pct"):
            if key not in metadata:
                raise ContractError(key, "flat metadata key missing; re-export the policy")
        if metadata["stage"] != contract.stage:
            raise ContractError(
                "stage", f"flat key says {metadata['stage']!r} but the contract says {contract.stage!r}"
            )
        try:
            flat_weak = float(metadata["soleus_weakness_pct"])
        except ValueError as e:
            raise ContractError("soleus_weakness_pct", f"not a number: {metadata['soleus_weakness_pct']!r}") from e
        if not math.isclose(flat_weak, contract.model_variant.soleus_weakness_pct, abs_tol=1e-9):
            raise ContractError(
                "soleus_weakness_pct",
                f"flat key says {flat_weak} but model_variant says {contract.model_variant.soleus_weakness_pct}",
            )
        return contract


# --------------------------------------------------------------------------- validation helpers


def _req(d: Mapping[str, Any], key: str, where: str = "") -> Any:
    if key not in d:
        raise ContractError(where + key, "missing")
    return d[key]


def _number(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ContractError(name, f"must be a finite number, got {v!r}")
    return float(v)


def _numbers(name: str, v: Any) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)):
        raise ContractError(name, f"must be a list of numbers, got {type(v).__name__}")
    return tuple(_number(f"{name}[{i}]", x) for i, x in enumerate(v))


def _text(name: str, v: Any, allow_empty: bool = False) -> str:
    if not isinstance(v, str) or (not allow_empty and not v.strip()):
        raise ContractError(name, f"must be a non-empty string, got {v!r}")
    return v


def _obs_spec(i: int, o: Any) -> ObservationSpec:
    where = f"observations[{i}]"
    if not isinstance(o, Mapping):
        raise ContractError(where, "must be an object {name, unit, frame, description}")
    return ObservationSpec(
        name=_req(o, "name", where + "."),
        unit=_req(o, "unit", where + "."),
        frame=_req(o, "frame", where + "."),
        description=_req(o, "description", where + "."),
    )


def _action_spec(a: Any) -> ActionSpec:
    if not isinstance(a, Mapping):
        raise ContractError("action", "must be an object {name, size, low, high, meaning}")
    size = _req(a, "size", "action.")
    if not isinstance(size, int) or isinstance(size, bool):
        raise ContractError("action.size", f"must be an integer, got {size!r}")
    low, high = _req(a, "low", "action."), _req(a, "high", "action.")
    if isinstance(low, (int, float)) and not isinstance(low, bool) and size > 0:
        low = [low] * size
    if isinstance(high, (int, float)) and not isinstance(high, bool) and size > 0:
        high = [high] * size
    names = a.get("element_names", [])
    if not isinstance(names, list):
        raise ContractError("action.element_names", "must be a list of strings")
    return ActionSpec(
        name=_req(a, "name", "action."),
        size=size,
        low=_numbers("action.low", low),
        high=_numbers("action.high", high),
        meaning=_req(a, "meaning", "action."),
        element_names=tuple(names),
    )


def _variant(v: Any) -> ModelVariant:
    if not isinstance(v, Mapping):
        raise ContractError("model_variant", "must be an object {muscle, strength_pct, soleus_weakness_pct}")
    return ModelVariant(
        muscle=_req(v, "muscle", "model_variant."),
        strength_pct=_number("model_variant.strength_pct", _req(v, "strength_pct", "model_variant.")),
        soleus_weakness_pct=_number(
            "model_variant.soleus_weakness_pct", _req(v, "soleus_weakness_pct", "model_variant.")
        ),
    )


def _normalization(n: Any) -> ObsNormalization:
    if not isinstance(n, Mapping):
        raise ContractError("obs_normalization", "must be null or an object {mean, std, clip, in_graph}")
    in_graph = n.get("in_graph", True)
    if not isinstance(in_graph, bool):
        raise ContractError("obs_normalization.in_graph", f"must be true or false, got {in_graph!r}")
    return ObsNormalization(
        mean=_numbers("obs_normalization.mean", _req(n, "mean", "obs_normalization.")),
        std=_numbers("obs_normalization.std", _req(n, "std", "obs_normalization.")),
        clip=_number("obs_normalization.clip", _req(n, "clip", "obs_normalization.")),
        in_graph=in_graph,
    )


def _validate(c: PolicyContract) -> None:
    """Check every field of a contract; raise ContractError naming the first bad one."""
    if c.contract_version != CONTRACT_VERSION:
        raise ContractError("contract_version", f"must be {CONTRACT_VERSION}, got {c.contract_version!r}")
    if c.stage not in STAGES:
        raise ContractError("stage", f"must be one of {STAGES}, got {c.stage!r}")
    if not c.observations:
        raise ContractError("observations", "must list at least one observation")
    seen: set[str] = set()
    for i, o in enumerate(c.observations):
        if not isinstance(o, ObservationSpec):
            raise ContractError(f"observations[{i}]", "must be an ObservationSpec")
        _text(f"observations[{i}].name", o.name)
        _text(f"observations[{i}].unit", o.unit)
        _text(f"observations[{i}].frame", o.frame)
        _text(f"observations[{i}].description", o.description, allow_empty=True)
        if o.name in seen:
            raise ContractError(f"observations[{i}].name", f"duplicate observation name {o.name!r}")
        seen.add(o.name)
    a = c.action
    _text("action.name", a.name)
    _text("action.meaning", a.meaning)
    if not isinstance(a.size, int) or isinstance(a.size, bool) or a.size < 1:
        raise ContractError("action.size", f"must be a positive integer, got {a.size!r}")
    for key in ("low", "high"):
        vals = getattr(a, key)
        if len(vals) != a.size:
            raise ContractError(f"action.{key}", f"has {len(vals)} values, action.size is {a.size}")
        _numbers(f"action.{key}", list(vals))
    for i, (lo, hi) in enumerate(zip(a.low, a.high)):
        if not lo < hi:
            raise ContractError("action.low", f"element {i}: low {lo} must be below high {hi}")
    if a.element_names:
        if len(a.element_names) != a.size:
            raise ContractError(
                "action.element_names", f"has {len(a.element_names)} names, action.size is {a.size}"
            )
        for i, n in enumerate(a.element_names):
            _text(f"action.element_names[{i}]", n)
    period = _number("control_period_s", c.control_period_s)
    if not 0.0 < period <= 1.0:
        raise ContractError("control_period_s", f"must be in (0, 1] s, got {period}")
    v = c.model_variant
    _text("model_variant.muscle", v.muscle)
    strength = _number("model_variant.strength_pct", v.strength_pct)
    weak = _number("model_variant.soleus_weakness_pct", v.soleus_weakness_pct)
    if not 0.0 < strength <= 100.0:
        raise ContractError("model_variant.strength_pct", f"must be in (0, 100], got {strength}")
    if not 0.0 <= weak < 100.0:
        raise ContractError("model_variant.soleus_weakness_pct", f"must be in [0, 100), got {weak}")
    if v.muscle == "soleus_r" and not math.isclose(strength + weak, 100.0, abs_tol=1e-6):
        raise ContractError(
            "model_variant.soleus_weakness_pct",
            f"for muscle soleus_r, strength_pct ({strength}) + soleus_weakness_pct ({weak}) must be 100",
        )
    for key in ("training_config_sha256", "source_checkpoint_sha256"):
        val = getattr(c, key)
        if not isinstance(val, str) or not _SHA256_RE.match(val):
            raise ContractError(key, f"must be 64 lowercase hex digits, got {val!r}")
    if not isinstance(c.library_versions, Mapping) or not c.library_versions:
        raise ContractError("library_versions", "must be a non-empty {package: version} object")
    for k, val in c.library_versions.items():
        if not isinstance(k, str) or not isinstance(val, str):
            raise ContractError("library_versions", f"entries must be strings, got {k!r}: {val!r}")
    n = c.obs_normalization
    if n is not None:
        if not isinstance(n, ObsNormalization):
            raise ContractError("obs_normalization", "must be None or an ObsNormalization")
        for key in ("mean", "std"):
            vals = _numbers(f"obs_normalization.{key}", list(getattr(n, key)))
            if len(vals) != len(c.observations):
                raise ContractError(
                    f"obs_normalization.{key}",
                    f"has {len(vals)} values for {len(c.observations)} observations",
                )
        if any(s <= 0.0 for s in n.std):
            raise ContractError("obs_normalization.std", "every std must be > 0")
        if _number("obs_normalization.clip", n.clip) <= 0.0:
            raise ContractError("obs_normalization.clip", f"must be > 0, got {n.clip}")
    _text("input_name", c.input_name)
    _text("output_name", c.output_name)
    if c.input_name == c.output_name:
        raise ContractError("output_name", "must differ from input_name")
    try:
        json.dumps(dict(c.extra), allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ContractError("extra", f"must be JSON-serialisable ({e})") from e


# --------------------------------------------------------------------------- canonical layouts

_SAGITTAL = "sagittal plane, model coordinate sign (dorsiflexion / hip flexion / knee extension +)"
_GRF_V = "ground frame, vertical, upward +, normalised by body weight"
_GRF_H = "ground frame, horizontal along walking direction, forward +, normalised by body weight"

ORTHOSIS_OBSERVATIONS: tuple[ObservationSpec, ...] = (
    ObservationSpec("ankle_angle_r", "rad", _SAGITTAL, "right ankle joint angle (human)"),
    ObservationSpec("ankle_velocity_r", "rad/s", _SAGITTAL, "right ankle angular velocity (human)"),
    ObservationSpec(
        "orthosis_angle", "rad", "orthosis joint, plantarflexion negative", "orthosis joint angle"
    ),
    ObservationSpec(
        "orthosis_velocity", "rad/s", "orthosis joint, plantarflexion negative", "orthosis joint velocity"
    ),
    ObservationSpec("grf_r_vertical", "BW", _GRF_V, "right foot ground reaction force, vertical"),
    ObservationSpec("grf_r_horizontal", "BW", _GRF_H, "right foot ground reaction force, horizontal"),
    ObservationSpec("grf_l_vertical", "BW", _GRF_V, "left foot ground reaction force, vertical"),
    ObservationSpec("grf_l_horizontal", "BW", _GRF_H, "left foot ground reaction force, horizontal"),
)
"""The 8 Stage 2 / device observations, in policy input order."""

MUSCLES: tuple[str, ...] = tuple(
    f"{m}_{side}"
    for side in ("r", "l")
    for m in (
        "hamstrings",
        "bifemsh",
        "glut_max",
        "iliopsoas",
        "rect_fem",
        "vasti",
        "gastroc",
        "soleus",
        "tib_ant",
    )
)
"""The 18 muscles of gait10dof18musc in model actuator order (right leg first)."""

_JOINTS: tuple[tuple[str, str, str], ...] = (
    ("pelvis_tilt", "pelvis_tilt_velocity", "pelvis tilt about the ground z axis (model pelvis_tilt coordinate)"),
    ("hip_angle_r", "hip_velocity_r", "right hip flexion (model hip_flexion_r), flexion +"),
    ("knee_angle_r", "knee_velocity_r", "right knee (model knee_angle_r), extension +"),
    ("ankle_angle_r", "ankle_velocity_r", "right ankle (model ankle_angle_r), dorsiflexion +"),
    ("hip_angle_l", "hip_velocity_l", "left hip flexion (model hip_flexion_l), flexion +"),
    ("knee_angle_l", "knee_velocity_l", "left knee (model knee_angle_l), extension +"),
    ("ankle_angle_l", "ankle_velocity_l", "left ankle (model ankle_angle_l), dorsiflexion +"),
)

HUMAN_OBSERVATIONS: tuple[ObservationSpec, ...] = (
    tuple(
        ObservationSpec(f"activation_{m}", "1", "muscle activation 0..1", f"activation of muscle {m}")
        for m in MUSCLES
    )
    + tuple(ObservationSpec(a, "rad", _SAGITTAL, d + ", angle") for a, _, d in _JOINTS)
    + tuple(
        ObservationSpec(v, "rad/s", _SAGITTAL, d + ", angular velocity") for _, v, d in _JOINTS
    )
    + (
        ObservationSpec(
            "pelvis_velocity_x", "m/s", "ground frame, walking direction, forward +", "pelvis forward velocity"
        ),
    )
    + ORTHOSIS_OBSERVATIONS[4:8]
)
"""The 37 Stage 1 observations: 18 activations, 7 angles, 7 velocities, pelvis speed, 4 GRFs."""

ORTHOSIS_OBSERVATION_NAMES: tuple[str, ...] = tuple(o.name for o in ORTHOSIS_OBSERVATIONS)
HUMAN_OBSERVATION_NAMES: tuple[str, ...] = tuple(o.name for o in HUMAN_OBSERVATIONS)

ORTHOSIS_ACTION = ActionSpec(
    name="actuator_activation",
    size=1,
    low=(0.0,),
    high=(1.0,),
    meaning="pneumatic actuator activation 0..1 (0 = no assist, 1 = full plantarflexion assist)",
)
HUMAN_ACTION = ActionSpec(
    name="muscle_excitations",
    size=len(MUSCLES),
    low=(0.0,) * len(MUSCLES),
    high=(1.0,) * len(MUSCLES),
    meaning="muscle excitation 0..1 per muscle, in element_names order",
    element_names=MUSCLES,
)


def canonical_observations(stage: str) -> tuple[ObservationSpec, ...]:
    """The canonical observation layout for ``stage`` (``orthosis`` or ``human``)."""
    if stage == "orthosis":
        return ORTHOSIS_OBSERVATIONS
    if stage == "human":
        return HUMAN_OBSERVATIONS
    raise ContractError("stage", f"must be one of {STAGES}, got {stage!r}")


def canonical_action(stage: str) -> ActionSpec:
    """The canonical action of ``stage``: 1 actuator activation, or 18 muscle excitations."""
    if stage == "orthosis":
        return ORTHOSIS_ACTION
    if stage == "human":
        return HUMAN_ACTION
    raise ContractError("stage", f"must be one of {STAGES}, got {stage!r}")


def observation_diff(expected: Sequence[str], actual: Sequence[str]) -> str | None:
    """Describe how two ordered observation name lists differ, or None when identical."""
    expected, actual = list(expected), list(actual)
    if expected == actual:
        return None
    missing = [n for n in expected if n not in actual]
    extra = [n for n in actual if n not in expected]
    parts = []
    if len(expected) != len(actual):
        parts.append(f"expected {len(expected)} observations, artifact has {len(actual)}")
    if missing:
        parts.append(f"missing {missing}")
    if extra:
        parts.append(f"unexpected {extra}")
    if not missing and not extra:
        i = next(i for i, (e, a) in enumerate(zip(expected, actual)) if e != a)
        parts.append(f"same names in a different order: first difference at index {i} "
                     f"(expected {expected[i]!r}, artifact has {actual[i]!r})")
    return "; ".join(parts)
