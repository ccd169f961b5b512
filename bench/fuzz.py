"""Fuzzing the device's input surfaces (issue 9): `python -m bench.fuzz [--n 1000000] [--seed 0]`.

Seeded, structure-aware mutation fuzzing (valid inputs mutated by bit flips, byte overwrites with
interesting values, inserts, deletes, truncations, splices, plus purely random inputs) of:

- ``can_decode``: `Contract.decode(id, data)`; only `Decoded` or a `FrameError` may come out. Every
  mutated frame that still decodes is compared with the frame it came from: an accepted change is a CRC
  collision (the 8-bit E2E CRC lets about 1/256 of random multi-bit corruptions through; all 1- and
  2-bit flips must be caught). Counted, not a crash.
- ``controller_rx``: random and mutated frames (any id, any length, error frames, 29-bit ids) fed over
  a python-can virtual bus to a real `Controller` stepping; `step()` must never raise and never report
  an internal error; input = one frame.
- ``config_tree`` / ``config_text``: `config_from_dict` on mutated trees of the shipped config and
  `load_config` on mutated YAML text (bytes, not necessarily UTF-8); only `ConfigError` may come out.
- ``calibration``: `load_calibration` on mutated YAML; only `CalibrationFileError`.
- ``policy``: `PolicyRunner.load` on mutated ONNX artifacts (the shipped one); only `PolicyError`.

Each target runs in its own child process, so a hard crash (a segfault in ONNX Runtime, say) is
counted with the input that caused it (saved under --out) instead of ending the run. The last line is
one JSON object: inputs, outcomes and unhandled exceptions per target.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import random
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: share of the total inputs per target (slow targets get fewer)
WEIGHTS = {"can_decode": 0.80, "controller_rx": 0.12, "config_tree": 0.04, "config_text": 0.018,
           "calibration": 0.012, "policy": 0.01}
INTERESTING = (0x00, 0xFF, 0x7F, 0x80, 0x01, 0xFE, 0x55, 0xAA)


# ----------------------------------------------------------------------------- mutators
def mutate_bytes(rng: random.Random, data: bytes, max_len: int | None = None) -> bytes:
    b = bytearray(data)
    for _ in range(rng.choice((1, 1, 1, 2, 3, 8))):
        op = rng.randrange(8)
        if op == 0 and b:                                   # bit flip
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        elif op == 1 and b:                                 # interesting byte
            b[rng.randrange(len(b))] = rng.choice(INTERESTING)
        elif op == 2 and b:                                 # random byte
            b[rng.randrange(len(b))] = rng.randrange(256)
        elif op == 3:                                       # insert
            i = rng.randrange(len(b) + 1)
            b[i:i] = bytes(rng.randrange(256) for _ in range(rng.choice((1, 2, 4, 16))))
        elif op == 4 and b:                                 # delete a run
            i = rng.randrange(len(b))
            del b[i:i + rng.choice((1, 2, 8, 64))]
        elif op == 5 and b:                                 # truncate
            del b[rng.randrange(len(b)):]
        elif op == 6 and len(b) > 2:                        # duplicate a slice
            i, j = sorted(rng.sample(range(len(b)), 2))
            k = rng.randrange(len(b))
            b[k:k] = b[i:j][:256]
        elif op == 7 and len(b) >= 4:                       # 16/32-bit interesting value
            i = rng.randrange(len(b) - 3)
            b[i:i + 4] = rng.choice((b"\xff\xff\xff\x7f", b"\x00\x00\x00\x80", b"\xff\xff\xff\xff", b"\0\0\0\0"))
    if max_len is not None:
        del b[max_len:]
    return bytes(b)


_VALUES = (None, True, False, 0, -1, 1, 7, 2**31, 2**63, -(2**63), 10**400, 0.5, -1e308, 1e308,
           float("nan"), float("inf"), -float("inf"), "", "x" * 300, "virtual", "../../../etc/passwd",
           "\x00", [], [1, 2], [[]], {}, {"a": 1}, {"": None}, [None] * 3, "0x10", "1e3", "null")


def random_value(rng: random.Random, depth: int = 0):
    if depth < 2 and rng.random() < 0.15:
        if rng.random() < 0.5:
            return [random_value(rng, depth + 1) for _ in range(rng.randrange(4))]
        return {rng.choice(("a", "rate_hz", "path", "", "1")): random_value(rng, depth + 1) for _ in range(rng.randrange(3))}
    return copy.deepcopy(rng.choice(_VALUES))   # never share (and so never mutate) the pool's lists


def _paths(tree, prefix=()):
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield prefix + (i,)
            yield from _paths(v, prefix + (i,))


def mutate_tree(rng: random.Random, base: dict) -> dict:
    tree = copy.deepcopy(base)
    paths = list(_paths(tree))
    for _ in range(rng.choice((1, 1, 2, 3))):
        path = rng.choice(paths)
        parent = tree
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        op = rng.randrange(4)
        try:
            if op == 0 and isinstance(parent, dict):
                del parent[key]
            elif op == 1 and isinstance(parent, dict):
                parent[rng.choice(("bogus", key + "_", "x"))] = random_value(rng)
            else:
                parent[key] = random_value(rng)
        except (KeyError, IndexError, TypeError):
            pass
        paths = list(_paths(tree))
        if not paths:
            break
    return tree


# ----------------------------------------------------------------------------- targets
class Outcome:
    def __init__(self, name: str):
        self.name = name
        self.inputs = 0
        self.counts: dict[str, int] = {}
        self.unhandled: dict[str, int] = {}
        self.examples: list[str] = []
        self.extra: dict[str, int] = {}

    def ok(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def bad(self, exc: BaseException, data) -> None:
        key = f"{type(exc).__name__}: {str(exc)[:120]}"
        self.unhandled[key] = self.unhandled.get(key, 0) + 1
        if len(self.examples) < 5:
            self.examples.append(f"{key} on {data!r:.200}\n{traceback.format_exc(limit=3)}")

    def as_dict(self) -> dict:
        return {"inputs": self.inputs, "outcomes": self.counts, "unhandled": sum(self.unhandled.values()),
                "unhandled_kinds": self.unhandled, "examples": self.examples, **self.extra}


def _valid_frames(codec, rng):
    out = []
    for spec in codec.frames:
        sig = {}
        for s in spec.payload:
            lo, hi = s.minimum, s.maximum
            sig[s.name] = rng.uniform(lo, hi) if hi > lo else lo
        out.append((spec.frame_id, codec.encode(spec.name, sig, rng.randrange(16), rng.randrange(4096))))
    return out


def fuzz_can_decode(n: int, seed: int, out_dir: Path) -> Outcome:
    from device.protocol import FrameError, load_contract

    codec = load_contract()
    o = Outcome("can_decode")
    rng = random.Random(seed)
    ids = [f.frame_id for f in codec.frames]
    pool = _valid_frames(codec, rng)
    collisions = flips_missed = 0
    for i in range(n):
        if i % 997 == 0:
            pool = _valid_frames(codec, rng)
        r = rng.random()
        orig = None
        if r < 0.6:
            fid, orig = rng.choice(pool)
            data = mutate_bytes(rng, orig, max_len=12)
        elif r < 0.7:                                       # exactly 1 or 2 bit flips: CRC must catch
            fid, orig = rng.choice(pool)
            b = bytearray(orig)
            for bit in rng.sample(range(64), rng.choice((1, 2))):
                b[bit // 8] ^= 1 << (bit % 8)
            data = bytes(b)
        elif r < 0.85:
            fid = rng.choice(ids)
            data = bytes(rng.randrange(256) for _ in range(rng.choice((0, 1, 7, 8, 8, 8, 9, 64))))
        else:
            fid = rng.choice((rng.randrange(0x800), rng.randrange(1 << 29), -1, 1 << 40))
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(10)))
        o.inputs += 1
        try:
            codec.decode(fid, data)
        except FrameError as e:
            o.ok(type(e).__name__)
            continue
        except Exception as e:  # noqa: BLE001 - that is what we are looking for
            o.bad(e, (fid, data))
            continue
        if orig is not None and data != orig:
            collisions += 1
            if r >= 0.6:
                flips_missed += 1
            o.ok("decoded_mutated (CRC collision)")
        else:
            o.ok("decoded")
    o.extra = {"crc_collisions": collisions, "one_or_two_bit_flips_missed": flips_missed}
    return o


def fuzz_controller_rx(n: int, seed: int, out_dir: Path) -> Outcome:
    import can

    from device.config import config_from_dict
    from device.loop import build_controller
    from device.protocol import load_contract
    from device.scripted_mcu import GaitScript, ScriptedMcu

    codec = load_contract()
    o = Outcome("controller_rx")
    rng = random.Random(seed)
    channel = f"fuzz-{os.getpid()}"
    cfg = config_from_dict({"bus": {"channel": channel}, "logging": {"enabled": False}}, ROOT / "device")
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    mcu = ScriptedMcu(buses[1], GaitScript())
    ctl = build_controller(cfg, bus=buses[0])
    fuzzer = buses[2]
    ids = [f.frame_id for f in codec.frames]
    pool = _valid_frames(codec, rng)
    k = 0
    internal = 0
    try:
        while o.inputs < n:
            t = k * 0.002
            if rng.random() < 0.7:
                mcu.step(t)                                 # real traffic underneath, so the loop runs
            for _ in range(rng.randrange(1, 12)):
                kind = rng.random()
                if kind < 0.5:
                    fid, orig = rng.choice(pool)
                    msg = can.Message(arbitration_id=fid, data=mutate_bytes(rng, orig, max_len=8),
                                      is_extended_id=False)
                elif kind < 0.8:
                    msg = can.Message(arbitration_id=rng.choice(ids + [rng.randrange(0x800)]),
                                      data=bytes(rng.randrange(256) for _ in range(rng.randrange(9))),
                                      is_extended_id=False)
                elif kind < 0.95:
                    msg = can.Message(arbitration_id=rng.randrange(1 << 29), is_extended_id=True,
                                      data=bytes(rng.randrange(256) for _ in range(8)))
                else:
                    msg = can.Message(is_error_frame=True, is_extended_id=False, dlc=0)
                fuzzer.send(msg)
                o.inputs += 1
            try:
                out = ctl.step(10_000_000_000 + int(t * 1e9))
            except Exception as e:  # noqa: BLE001
                o.bad(e, "step")
                break
            o.ok(out.state.name)
            if "internal error" in ctl.safety.reason and ctl.safety.state.name == "FAULT":
                internal += 1
                o.bad(RuntimeError(ctl.safety.reason), "internal error")
            if ctl.safety.state.name == "FAULT" and rng.random() < 0.05:
                ctl.request_reset()
            k += 1
    finally:
        for b in buses:
            b.shutdown()
    o.extra = {"control_periods": k, "faults": ctl.safety.fault_count, "foreign_frames": ctl.foreign_frames,
               "e2e_errors": ctl.e2e_errors}
    return o


def _shipped_config_tree() -> dict:
    import yaml

    return yaml.safe_load((ROOT / "device" / "default_config.yaml").read_text())


def fuzz_config_tree(n: int, seed: int, out_dir: Path) -> Outcome:
    from device.config import ConfigError, config_from_dict

    base = _shipped_config_tree()
    o = Outcome("config_tree")
    rng = random.Random(seed)
    for _ in range(n):
        tree = mutate_tree(rng, base) if rng.random() < 0.95 else random_value(rng)
        o.inputs += 1
        try:
            config_from_dict(tree, ROOT / "device")
        except ConfigError:
            o.ok("ConfigError")
        except Exception as e:  # noqa: BLE001
            o.bad(e, tree)
        else:
            o.ok("valid")
    return o


def _text_target(name: str, n: int, seed: int, out_dir: Path, base: bytes, loader, expected) -> Outcome:
    o = Outcome(name)
    rng = random.Random(seed)
    with tempfile.TemporaryDirectory(dir=out_dir) as td:
        f = Path(td) / "input.yaml"
        for _ in range(n):
            if rng.random() < 0.9:
                data = mutate_bytes(rng, base)
            else:
                lines = base.split(b"\n")
                rng.shuffle(lines)
                data = b"\n".join(lines[: rng.randrange(len(lines) + 1)])
            f.write_bytes(data)
            o.inputs += 1
            try:
                loader(f)
            except expected as e:
                o.ok(type(e).__name__)
            except Exception as e:  # noqa: BLE001
                o.bad(e, data)
            else:
                o.ok("valid")
    return o


def fuzz_config_text(n: int, seed: int, out_dir: Path) -> Outcome:
    from device.config import ConfigError, load_config

    base = (ROOT / "device" / "default_config.yaml").read_bytes()
    return _text_target("config_text", n, seed, out_dir, base, load_config, ConfigError)


def _calibration_base() -> bytes:
    """A valid calibration YAML, as `save_calibration` writes it (non-default values, so all sections)."""
    import dataclasses

    from device.calibration import Calibration, save_calibration

    cal = Calibration(body_weight_n=706.3)
    act = getattr(cal, "actuator", None)
    if act is not None and dataclasses.is_dataclass(act):
        cal = dataclasses.replace(cal, actuator=dataclasses.replace(act, delay_s=0.04))
    with tempfile.TemporaryDirectory() as td:
        return save_calibration(cal, Path(td) / "cal.yaml").read_bytes()


def fuzz_calibration(n: int, seed: int, out_dir: Path) -> Outcome:
    from device.calibration import CalibrationFileError, load_calibration

    return _text_target("calibration", n, seed, out_dir, _calibration_base(), load_calibration, CalibrationFileError)


def fuzz_policy(n: int, seed: int, out_dir: Path) -> Outcome:
    from device.policy import PolicyError, PolicyRunner

    base = (ROOT / "device" / "policies" / "example_orthosis_untrained.onnx").read_bytes()
    o = Outcome("policy")
    rng = random.Random(seed)
    current = out_dir / "policy_current_input.onnx"     # left behind if ORT takes the process down
    for _ in range(n):
        data = mutate_bytes(rng, base) if rng.random() < 0.97 else bytes(rng.randrange(256) for _ in range(rng.randrange(64)))
        current.write_bytes(data)
        o.inputs += 1
        try:
            PolicyRunner.load(current)
        except PolicyError:
            o.ok("PolicyError")
        except Exception as e:  # noqa: BLE001
            o.bad(e, data[:64])
        else:
            o.ok("loaded")
    current.unlink(missing_ok=True)
    return o


TARGETS = {"can_decode": fuzz_can_decode, "controller_rx": fuzz_controller_rx, "config_tree": fuzz_config_tree,
           "config_text": fuzz_config_text, "calibration": fuzz_calibration, "policy": fuzz_policy}


# ----------------------------------------------------------------------------- driver
def _child(target: str, n: int, seed: int, out_dir: Path) -> int:
    t = time.perf_counter()
    o = TARGETS[target](n, seed, out_dir)
    d = o.as_dict()
    d["wall_s"] = time.perf_counter() - t
    print("RESULT " + json.dumps(d, default=str), flush=True)
    return 0


def run(total: int, seed: int, out_dir: Path, targets: list[str]) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    weights = {t: WEIGHTS[t] for t in targets}
    s = sum(weights.values())
    results = {}
    for i, t in enumerate(targets):
        n = max(1, int(round(total * weights[t] / s)))
        print(f"fuzz: {t}: {n} inputs ...", file=sys.stderr, flush=True)
        cmd = [sys.executable, "-m", "bench.fuzz", "--child", t, "--n", str(n), "--seed", str(seed + i),
               "--out", str(out_dir)]
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        line = next((x for x in p.stdout.splitlines()[::-1] if x.startswith("RESULT ")), None)
        if line is None:
            results[t] = {"inputs": n, "crashed": True, "returncode": p.returncode, "unhandled": 1,
                          "stderr": p.stderr[-2000:]}
        else:
            results[t] = json.loads(line[7:])
        r = results[t]
        print(f"fuzz: {t}: {r['inputs']} inputs, {r['unhandled']} unhandled, outcomes {r.get('outcomes')}",
              file=sys.stderr, flush=True)
    return {"bench": "fuzz", "seed": seed, "inputs": sum(r["inputs"] for r in results.values()),
            "unhandled": sum(r["unhandled"] for r in results.values()),
            "crashes": sum(1 for r in results.values() if r.get("crashed")), "targets": results}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.fuzz", description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="total inputs over all targets")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/fuzz", help="scratch files and crashing inputs")
    ap.add_argument("--targets", default=",".join(TARGETS), help="comma-separated subset")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    out = Path(a.out).resolve()
    if a.child:
        return _child(a.child, a.n, a.seed, out)
    targets = [t.strip() for t in a.targets.split(",") if t.strip()]
    bad = [t for t in targets if t not in TARGETS]
    if bad:
        ap.error(f"unknown targets {bad}; valid: {list(TARGETS)}")
    t = time.perf_counter()
    res = run(a.n, a.seed, out, targets)
    res["wall_s"] = time.perf_counter() - t
    for r in res["targets"].values():
        r.pop("examples", None) if not r.get("unhandled") else None
    print(json.dumps(res, default=str))
    return 0 if res["unhandled"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
