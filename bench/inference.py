"""Benchmark: policy inference latency on this machine, one process, all paths side by side.

    .venv/bin/python -m bench.inference [--artifact PATH] [--calls 20000] [--rounds 10]

Paths (same artifact, same observations; ONNX Runtime single-thread session from device.policy):
  runner_run        PolicyRunner.run: copy-in, finite checks, IOBinding run, copy-out (what the loop calls)
  runner_in_place   PolicyRunner.run_in_place on an observation written into runner.obs_buffer
  iobinding_bare    the runner's bound IOBinding call alone (no copies, no checks)
  iobinding_public  InferenceSession.run_with_iobinding(binding) (public Python wrapper)
  ort_values        InferenceSession.run_with_ort_values with a preallocated input OrtValue
  ort_values_bare   the C++ session's run_with_ort_values (skips the Python wrapper's validation)
  session_run       InferenceSession.run with a numpy input
  numpy_forward     the same weights evaluated with numpy (Gemm/ReLU/Tanh/rescale read from the file)
  timer_floor       an empty call, the cost of the timing itself

Calls are timed one by one with perf_counter_ns, interleaved in rounds so machine noise hits every
path alike. Prints a table, then ONE JSON object as the last line (p50/p99/mean in microseconds).
"""

from __future__ import annotations

import argparse
import functools
import json
import platform
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from device.policy import PolicyRunner

DEFAULT_ARTIFACT = Path(__file__).resolve().parents[1] / "device" / "policies" / "example_orthosis_untrained.onnx"


def numpy_forward_from_onnx(path: Path, runner: PolicyRunner):
    """A numpy function computing the artifact's graph (Gemm/Relu/Tanh chain + rescale)."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(path))
    inits = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    layers: list[tuple[np.ndarray, np.ndarray]] = []
    acts: list[str] = []
    for node in m.graph.node:
        if node.op_type == "Gemm":
            attrs = {a.name: helper_attr(a) for a in node.attribute}
            w = inits[node.input[1]].astype(np.float32)
            w = w.T if attrs.get("transB", 0) else w
            layers.append((np.ascontiguousarray(w), inits[node.input[2]].astype(np.float32)))
        elif node.op_type in ("Relu", "Tanh"):
            acts.append(node.op_type)
    if len(layers) < 2 or acts[-1] != "Tanh" or runner.contract.obs_normalization is not None:
        raise SystemExit("numpy forward supports un-normalised Gemm/ReLU MLP actors ending in Tanh only")
    hidden = layers[:-1]
    w_out, b_out = layers[-1]
    low = np.asarray(runner.contract.action.low, np.float32)
    span = np.asarray(runner.contract.action.high, np.float32) - low

    def forward(x: np.ndarray) -> np.ndarray:
        h = x
        for w, b in hidden:
            h = np.maximum(h @ w + b, 0.0)
        return low + 0.5 * (np.tanh(h @ w_out + b_out) + 1.0) * span

    return forward


def helper_attr(a):
    from onnx import helper

    return helper.get_attribute_value(a)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--artifact", type=Path, default=DEFAULT_ARTIFACT)
    ap.add_argument("--calls", type=int, default=20_000, help="timed calls per path")
    ap.add_argument("--rounds", type=int, default=10, help="interleaved rounds")
    a = ap.parse_args(argv)

    runner = PolicyRunner.load(a.artifact)
    c = runner.contract
    rng = np.random.default_rng(0)
    obs_pool = rng.uniform(-1, 1, size=(256, runner.n_obs)).astype(np.float32)
    obs = obs_pool[0].copy()
    x2d = obs.reshape(1, -1).copy()
    sess = runner.session
    binding = sess.io_binding()
    in_val = ort.OrtValue.ortvalue_from_numpy(x2d)
    out_val = ort.OrtValue.ortvalue_from_numpy(np.zeros((1, runner.n_act), np.float32))
    binding.bind_ortvalue_input(c.input_name, in_val)
    binding.bind_ortvalue_output(c.output_name, out_val)
    fwd = numpy_forward_from_onnx(a.artifact, runner)
    in_name, out_names = c.input_name, [c.output_name]

    # all paths must compute the same thing before their speed means anything
    for x in obs_pool[:32]:
        r = runner.run(x)
        runner.obs_buffer[:] = x
        if np.abs(runner.run_in_place() - r).max() > 0:
            raise SystemExit("run_in_place disagrees with run")
        x2d[0] = x
        sess.run_with_iobinding(binding)
        for other in (runner.run_plain(x), out_val.numpy()[0],
                      sess.run_with_ort_values(out_names, {in_name: in_val})[0].numpy()[0], fwd(x2d)[0]):
            if np.abs(np.asarray(other, np.float64) - r).max() > 1e-5:
                raise SystemExit(f"paths disagree: {other} vs {r}")

    def noop() -> None:
        return None

    bare = runner._run_bound
    paths = {
        "runner_run": lambda: runner.run(obs),
        "runner_in_place": runner.run_in_place,
        "iobinding_bare": bare,
        "iobinding_public": lambda: sess.run_with_iobinding(binding),
        "ort_values": lambda: sess.run_with_ort_values(out_names, {in_name: in_val}),
        "ort_values_bare": functools.partial(sess._sess.run_with_ort_values, {in_name: in_val._get_c_value()},
                                             out_names, None),
        "session_run": lambda: sess.run(out_names, {in_name: x2d}),
        "numpy_forward": lambda: fwd(x2d),
        "timer_floor": noop,
    }
    per_round = max(1, a.calls // a.rounds)
    samples = {k: np.empty(per_round * a.rounds, dtype=np.int64) for k in paths}
    clock = time.perf_counter_ns
    runner.obs_buffer[:] = obs
    for f in paths.values():  # warm-up
        for _ in range(500):
            f()
    for r in range(a.rounds):
        for name, f in paths.items():
            buf = samples[name]
            base = r * per_round
            for i in range(per_round):
                t0 = clock()
                f()
                buf[base + i] = clock() - t0

    stats = {}
    for name, s in samples.items():
        us = s / 1000.0
        stats[name] = {"p50_us": round(float(np.percentile(us, 50)), 3),
                       "p99_us": round(float(np.percentile(us, 99)), 3),
                       "mean_us": round(float(us.mean()), 3)}
    ref = stats["numpy_forward"]["p50_us"]
    for name in stats:
        stats[name]["p50_ratio_to_numpy"] = round(stats[name]["p50_us"] / ref, 3)
    print(f"artifact {a.artifact.name}: {runner.n_obs} obs -> {runner.n_act} action, "
          f"{per_round * a.rounds} calls per path, {a.rounds} interleaved rounds")
    print(f"{'path':<18}{'p50 us':>10}{'p99 us':>10}{'mean us':>10}{'p50/numpy':>11}")
    for name, s in stats.items():
        print(f"{name:<18}{s['p50_us']:>10.2f}{s['p99_us']:>10.2f}{s['mean_us']:>10.2f}{s['p50_ratio_to_numpy']:>11.2f}")
    result = {
        "bench": "inference",
        "artifact": a.artifact.name,
        "n_obs": runner.n_obs,
        "n_act": runner.n_act,
        "calls_per_path": per_round * a.rounds,
        "onnxruntime": ort.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "goal_runner_p50_us": 5.0,
        "goal_met": stats["runner_run"]["p50_us"] <= 5.0,
        "paths": stats,
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
