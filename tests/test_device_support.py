"""Shared helpers for the device tests (no tests here): a tiny, valid, contract-carrying ONNX policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from policy_export.contract import (
    ORTHOSIS_ACTION,
    ORTHOSIS_OBSERVATIONS,
    ModelVariant,
    PolicyContract,
)


def make_policy_onnx(path: Path, angle_threshold: float = 0.08, grf_threshold: float = 0.5,
                     gain: float = 40.0, control_period_s: float = 0.005, nan: bool = False) -> Path:
    """Write a policy ``a = sigmoid(g (angle - a0)) * sigmoid(g/2 (grf_r - f0))`` with the contract.

    The paper's orthosis policy fires when the ankle angle and the right vertical GRF are both high;
    this graph does the same. `nan=True` adds ``0 * log(angle + 0.5)``: NaN once the orthosis angle
    drops below -0.5 rad (a policy that fails at run time, for the policy-error tests).
    """
    w = np.zeros((8, 2), dtype=np.float32)
    w[2, 0] = gain  # orthosis_angle
    w[4, 1] = gain / 2  # grf_r_vertical
    b = np.array([-gain * angle_threshold, -gain / 2 * grf_threshold], dtype=np.float32)
    nodes = [
        helper.make_node("MatMul", ["observation", "W"], ["z0"]),
        helper.make_node("Add", ["z0", "B"], ["z"]),
        helper.make_node("Sigmoid", ["z"], ["h"]),
        helper.make_node("ReduceProd", ["h"], ["p"], axes=[1], keepdims=1),
    ]
    inits = [numpy_helper.from_array(w, "W"), numpy_helper.from_array(b, "B")]
    if nan:
        sel = np.zeros((8, 1), dtype=np.float32)
        sel[2, 0] = 1.0
        nodes += [
            helper.make_node("MatMul", ["observation", "SEL"], ["ang"]),
            helper.make_node("Add", ["ang", "HALF"], ["ang1"]),
            helper.make_node("Log", ["ang1"], ["lg"]),
            helper.make_node("Mul", ["lg", "ZERO"], ["lg0"]),
            helper.make_node("Add", ["p", "lg0"], ["action"]),
        ]
        inits += [
            numpy_helper.from_array(sel, "SEL"),
            numpy_helper.from_array(np.full((1, 1), 0.5, dtype=np.float32), "HALF"),
            numpy_helper.from_array(np.zeros((1, 1), dtype=np.float32), "ZERO"),
        ]
    else:
        nodes.append(helper.make_node("Identity", ["p"], ["action"]))
    graph = helper.make_graph(
        nodes, "tiny_afo_policy",
        [helper.make_tensor_value_info("observation", TensorProto.FLOAT, [1, 8])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, 1])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=9)
    contract = PolicyContract(
        stage="orthosis",
        observations=ORTHOSIS_OBSERVATIONS,
        action=ORTHOSIS_ACTION,
        control_period_s=control_period_s,
        model_variant=ModelVariant(muscle="soleus_r", strength_pct=12.5, soleus_weakness_pct=87.5),
        training_config_sha256="0" * 64,
        source_checkpoint_sha256="1" * 64,
        library_versions={"onnx": onnx.__version__},
    )
    for k, v in contract.to_metadata().items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.checker.check_model(model)
    path = Path(path)
    path.write_bytes(model.SerializeToString())
    return path
