"""Device policy runner: load an ONNX policy artifact only if its contract matches, then run it fast.

No torch, no mujoco, no onnx: ONNX Runtime and numpy only. The artifact's contract is read with
``InferenceSession.get_modelmeta().custom_metadata_map`` and validated by
``policy_export.contract.PolicyContract.from_metadata``.

``PolicyRunner.run(obs)`` feeds the raw observation vector (units of the contract, e.g. rad, rad/s,
BW) and returns the action as float32, shape ``(action.size,)``, in the contract's action range.
Any problem (load or run) raises :class:`PolicyError`; the loop turns that into its safe state.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from policy_export.contract import (
    DEFAULT_CONTROL_PERIOD_S,
    ORTHOSIS_OBSERVATION_NAMES,
    ContractError,
    PolicyContract,
    observation_diff,
)

__all__ = ["ExpectedContract", "PolicyError", "PolicyRunner", "file_sha256", "make_session_options"]


class PolicyError(RuntimeError):
    """The policy artifact cannot be used (load refused) or produced an unusable output."""


@dataclass(frozen=True)
class ExpectedContract:
    """What the device configuration requires of a policy artifact.

    ``control_period_s``: the loop's policy period (s); the artifact's training period must be
    within ``period_rel_tol`` (fraction) of it. ``sha256``: if set, the artifact file's sha256 must
    equal it. ``soleus_weakness_pct``: if set, the artifact's model variant must match (abs 1e-6).
    """

    stage: str = "orthosis"
    observations: tuple[str, ...] = ORTHOSIS_OBSERVATION_NAMES
    control_period_s: float = DEFAULT_CONTROL_PERIOD_S
    period_rel_tol: float = 0.05
    action_size: int = 1
    action_low: float = 0.0
    action_high: float = 1.0
    sha256: str | None = None
    soleus_weakness_pct: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.control_period_s) and self.control_period_s > 0):
            raise ValueError(f"ExpectedContract.control_period_s must be > 0 s, got {self.control_period_s}")
        if not 0.0 <= self.period_rel_tol < 1.0:
            raise ValueError(f"ExpectedContract.period_rel_tol must be in [0, 1), got {self.period_rel_tol}")
        if self.sha256 is not None and (len(self.sha256) != 64 or not _is_hex(self.sha256)):
            raise ValueError(f"ExpectedContract.sha256 must be 64 hex digits, got {self.sha256!r}")
        object.__setattr__(self, "observations", tuple(self.observations))


def _is_hex(s: str) -> bool:
    try:
        int(s, 16)
    except ValueError:
        return False
    return True


def file_sha256(path: str | Path) -> str:
    """sha256 (hex) of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def make_session_options() -> ort.SessionOptions:
    """ONNX Runtime options for the device: one thread, sequential, full graph optimisation."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3
    return so


def _sniff_non_onnx(data: bytes) -> str | None:
    """A human hint when the bytes are obviously some other file type, else None."""
    if not data:
        return "the file is empty"
    if data[:2] == b"PK":
        return ("it is a zip archive (an SB3 checkpoint?); export it first with "
                "`afo-export SB3_ZIP -o OUT.onnx`")
    head = data[:64].lstrip()
    if head[:1] in (b"{", b"[") or head[:5] in (b"<?xml", b"<mujo"):
        return "it is a text file (JSON/XML), not an ONNX model"
    if data[:1] != b"\x08":
        return "it does not start like an ONNX protobuf (expected ir_version field first)"
    return None


class PolicyRunner:
    """A loaded, contract-checked policy with preallocated buffers for low-latency inference."""

    def __init__(self, session: ort.InferenceSession, contract: PolicyContract, path: Path, sha256: str):
        self.session = session
        self.contract = contract
        self.path = path
        self.sha256 = sha256
        self._stat_sig = _stat_signature(path)
        self._bad_sig: tuple | None = None
        self._bad_reason: str | None = None
        self.n_obs = len(contract.observations)
        self.n_act = contract.action.size
        # one contiguous buffer [obs | action]: a single dot product checks both for NaN/inf
        self._buf = np.zeros(self.n_obs + self.n_act, dtype=np.float32)
        self._ones = np.ones_like(self._buf)
        self._in_flat = self._buf[: self.n_obs]
        self._out_flat = self._buf[self.n_obs:]
        self._in_ort = ort.OrtValue.ortvalue_from_numpy(self._in_flat.reshape(1, self.n_obs))
        self._out_ort = ort.OrtValue.ortvalue_from_numpy(self._out_flat.reshape(1, self.n_act))
        self._binding = session.io_binding()
        self._binding.bind_ortvalue_input(contract.input_name, self._in_ort)
        self._binding.bind_ortvalue_output(contract.output_name, self._out_ort)
        self._run_bound = _bound_runner(session, self._binding)
        norm = contract.obs_normalization
        self._host_norm = None
        if norm is not None and not norm.in_graph:
            self._host_norm = (
                np.asarray(norm.mean, dtype=np.float32),
                np.asarray(norm.std, dtype=np.float32),
                np.float32(norm.clip),
            )

    # ------------------------------------------------------------------ loading

    @classmethod
    def load(cls, path: str | Path, expected: ExpectedContract | None = None) -> PolicyRunner:
        """Open ``path``, validate its contract against ``expected``, warm it up.

        Raises PolicyError saying what is wrong and what to do; ``expected=None`` checks only that the
        artifact is a valid policy (any stage, any observations).
        """
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as e:
            raise PolicyError(f"cannot read policy file {path}: {e}; check the `policy` path in the config") from e
        sha = hashlib.sha256(data).hexdigest()
        if expected is not None and expected.sha256 is not None and sha != expected.sha256.lower():
            raise PolicyError(
                f"policy {path}: sha256 {sha} differs from the configured {expected.sha256.lower()}; "
                "the file changed or the config names another artifact; update the config's sha256 "
                "only if this file is the one you mean to run"
            )
        hint = _sniff_non_onnx(data)
        if hint is not None and hint.startswith(("the file is empty", "it is a")):
            raise PolicyError(f"policy {path} is not an ONNX model: {hint}")
        try:
            session = ort.InferenceSession(data, sess_options=make_session_options(),
                                           providers=["CPUExecutionProvider"])
        except Exception as e:  # ORT raises several pybind exception types for bad files
            more = f" ({hint})" if hint else ""
            raise PolicyError(
                f"policy {path} could not be loaded by ONNX Runtime: the file is truncated, corrupt or "
                f"not an ONNX model{more} (or uses operators this onnxruntime {ort.__version__} lacks); re-copy or "
                f"re-export it. ORT said: {str(e).splitlines()[0][:300]}"
            ) from e
        try:
            meta = session.get_modelmeta().custom_metadata_map
        except Exception as e:  # noqa: BLE001 - e.g. metadata strings that are not UTF-8
            raise PolicyError(f"policy {path}: its metadata cannot be read ({type(e).__name__}: {e}); "
                              "the file is corrupt, re-copy or re-export it") from None
        try:
            contract = PolicyContract.from_metadata(meta)
        except ContractError as e:
            raise PolicyError(f"policy {path} has missing or invalid contract metadata: {e}") from e
        if expected is not None:
            _check_expected(path, contract, expected)
        _check_graph_io(path, session, contract)
        runner = cls(session, contract, path, sha)
        runner._warm_up()
        return runner

    def _warm_up(self) -> None:
        try:
            out = self.run(np.zeros(self.n_obs, dtype=np.float32))
        except PolicyError as e:
            raise PolicyError(f"policy {self.path} fails on a zero observation: {e}") from e
        lo = np.asarray(self.contract.action.low, dtype=np.float32)
        hi = np.asarray(self.contract.action.high, dtype=np.float32)
        if np.any(out < lo - 1e-6) or np.any(out > hi + 1e-6):
            raise PolicyError(
                f"policy {self.path} outputs {out.tolist()} for a zero observation, outside its declared "
                f"action range [{lo.tolist()}, {hi.tolist()}]; the export is broken, re-export it"
            )

    # ------------------------------------------------------------------ artifact watch

    def artifact_changed(self) -> str | None:
        """None while the file on disk is still the artifact that was verified and loaded, else why not.

        One ``os.stat`` per call (about 1 us); the file is re-hashed only when its inode, size or
        mtime changed, and a file whose bytes still have the loaded sha256 (touched, or restored) is
        accepted again. Meant to be called every control period: a policy file replaced mid-run (the
        running session no longer matches what the config pins) must lead to the safe state.
        """
        sig = _stat_signature(self.path)
        if sig == self._stat_sig:
            return None
        if sig is not None and sig == self._bad_sig:
            return self._bad_reason
        if sig is None:
            reason = f"policy file {self.path} disappeared while running"
        else:
            try:
                sha = file_sha256(self.path)
            except OSError as e:
                sha, reason = None, f"policy file {self.path} unreadable while running ({e.strerror})"
            if sha == self.sha256:
                self._stat_sig = sig
                self._bad_sig = self._bad_reason = None
                return None
            if sha is not None:
                reason = (f"policy file {self.path} replaced while running: sha256 {sha[:12]}... differs from "
                          f"the loaded {self.sha256[:12]}...; restart with a verified artifact")
        self._bad_sig, self._bad_reason = sig, reason
        return reason

    # ------------------------------------------------------------------ inference

    def run(self, obs) -> np.ndarray:
        """Action (float32, shape (action.size,)) for one raw observation vector (contract order/units).

        Returns a new array each call. Raises PolicyError on a wrong-sized or non-finite input, or a
        non-finite output (the policy still ran; its output is discarded).
        """
        inp = self._in_flat
        try:
            inp[:] = obs
        except (ValueError, TypeError) as e:
            raise PolicyError(
                f"observation must be {self.n_obs} numbers in the order {list(self.contract.observation_names)}; "
                f"got shape {np.shape(obs)}: {e}"
            ) from e
        if self._host_norm is not None:
            mean, std, clip = self._host_norm
            np.clip((inp - mean) / std, -clip, clip, out=inp)
        try:
            self._run_bound()
        except Exception as e:
            raise PolicyError(f"ONNX Runtime failed running the policy: {e}") from e
        # NaN/inf anywhere in [obs | action] makes the dot product non-finite (so do values ~1e38)
        if not math.isfinite(self._buf.dot(self._ones)):
            raise self._nonfinite_error()
        return self._out_flat.copy()

    @property
    def obs_buffer(self) -> np.ndarray:
        """The runner's float32 input vector (shape (n_obs,)): write an observation here, then call
        :meth:`run_in_place` to skip the copy that :meth:`run` makes."""
        return self._in_flat

    def run_in_place(self) -> np.ndarray:
        """Like :meth:`run` on the observation already in :attr:`obs_buffer` (which it may normalise in
        place when the contract asks for host-side normalisation)."""
        if self._host_norm is not None:
            mean, std, clip = self._host_norm
            np.clip((self._in_flat - mean) / std, -clip, clip, out=self._in_flat)
        try:
            self._run_bound()
        except Exception as e:
            raise PolicyError(f"ONNX Runtime failed running the policy: {e}") from e
        if not math.isfinite(self._buf.dot(self._ones)):
            raise self._nonfinite_error()
        return self._out_flat.copy()

    def _nonfinite_error(self) -> PolicyError:
        inp, out = self._in_flat.tolist(), self._out_flat.tolist()
        if not all(math.isfinite(v) and abs(v) < 1e37 for v in inp):
            return PolicyError(f"non-finite observation {inp}; refusing to use the policy output")
        return PolicyError(f"policy produced a non-finite action {out} for observation {inp}")

    def run_plain(self, obs) -> np.ndarray:
        """Reference path through ``InferenceSession.run`` (slower; for checks and benchmarks)."""
        x = np.asarray(obs, dtype=np.float32).reshape(1, self.n_obs)
        out = self.session.run([self.contract.output_name], {self.contract.input_name: x})[0]
        return np.asarray(out, dtype=np.float32).reshape(self.n_act)

    def describe(self) -> dict:
        """A short summary for `afo-device check` and logs."""
        c = self.contract
        return {
            "path": str(self.path),
            "sha256": self.sha256,
            "stage": c.stage,
            "observations": list(c.observation_names),
            "action": {"name": c.action.name, "size": c.action.size,
                       "low": list(c.action.low), "high": list(c.action.high)},
            "control_period_s": c.control_period_s,
            "model_variant": {"muscle": c.model_variant.muscle,
                              "strength_pct": c.model_variant.strength_pct,
                              "soleus_weakness_pct": c.model_variant.soleus_weakness_pct},
            "untrained": bool(c.extra.get("untrained", False)),
        }


def _stat_signature(path: Path) -> tuple | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def _bound_runner(session: ort.InferenceSession, binding: ort.IOBinding):
    """A zero-argument callable running ``session`` on ``binding``.

    Calls the C++ session directly when this onnxruntime exposes it (about 2 us less per call than the
    Python wrapper); otherwise the public ``run_with_iobinding``. Passing a RunOptions object costs
    tens of microseconds in onnxruntime 1.32, so none is passed.
    """
    sess, raw = getattr(session, "_sess", None), getattr(binding, "_iobinding", None)
    if sess is not None and raw is not None and hasattr(sess, "run_with_iobinding"):
        run_fast = functools.partial(sess.run_with_iobinding, raw, None)
        try:
            run_fast()
            return run_fast
        except Exception:
            pass
    return functools.partial(session.run_with_iobinding, binding)


def _check_expected(path: Path, c: PolicyContract, e: ExpectedContract) -> None:
    problems = []
    if c.stage != e.stage:
        problems.append(f"stage is {c.stage!r}, the device expects {e.stage!r}")
    diff = observation_diff(e.observations, c.observation_names)
    if diff:
        problems.append(f"observations differ: {diff}")
    rel = abs(c.control_period_s - e.control_period_s) / e.control_period_s
    if rel > e.period_rel_tol:
        problems.append(
            f"trained at control period {c.control_period_s} s ({1 / c.control_period_s:.1f} Hz), the device "
            f"runs the policy every {e.control_period_s} s ({1 / e.control_period_s:.1f} Hz); difference "
            f"{rel * 100:.1f} % exceeds the {e.period_rel_tol * 100:.1f} % tolerance"
        )
    if c.action.size != e.action_size:
        problems.append(f"action size is {c.action.size}, the device expects {e.action_size}")
    elif any(lo < e.action_low - 1e-9 or hi > e.action_high + 1e-9 for lo, hi in zip(c.action.low, c.action.high)):
        problems.append(
            f"action range [{list(c.action.low)}, {list(c.action.high)}] exceeds the device's "
            f"[{e.action_low}, {e.action_high}]"
        )
    if e.soleus_weakness_pct is not None and not math.isclose(
        c.model_variant.soleus_weakness_pct, e.soleus_weakness_pct, abs_tol=1e-6
    ):
        problems.append(
            f"trained for soleus weakness {c.model_variant.soleus_weakness_pct} %, the config asks for "
            f"{e.soleus_weakness_pct} %"
        )
    if problems:
        raise PolicyError(
            f"policy {path} does not match the device config: " + "; ".join(problems)
            + ". Use an artifact exported for this configuration, or fix the config."
        )


def _check_graph_io(path: Path, session: ort.InferenceSession, c: PolicyContract) -> None:
    inputs, outputs = session.get_inputs(), session.get_outputs()
    if len(inputs) != 1 or inputs[0].name != c.input_name:
        raise PolicyError(
            f"policy {path}: graph inputs {[i.name for i in inputs]} do not match the contract's single "
            f"input {c.input_name!r}; re-export the policy"
        )
    out_names = [o.name for o in outputs]
    if c.output_name not in out_names:
        raise PolicyError(
            f"policy {path}: graph outputs {out_names} lack the contract's output {c.output_name!r}; "
            "re-export the policy"
        )
    out = outputs[out_names.index(c.output_name)]
    for what, arg, n in (("input", inputs[0], len(c.observations)), ("output", out, c.action.size)):
        if arg.type != "tensor(float)":
            raise PolicyError(f"policy {path}: {what} {arg.name!r} has type {arg.type}, expected tensor(float)")
        shape = list(arg.shape)
        batch_ok = len(shape) == 2 and (shape[0] == 1 or not isinstance(shape[0], int))
        if not batch_ok or shape[1] != n:
            raise PolicyError(
                f"policy {path}: {what} {arg.name!r} has shape {shape}, the contract needs [1, {n}]; "
                "re-export the policy"
            )
