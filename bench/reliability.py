"""The whole reliability campaign (issue 9) from one command: `python -m bench.reliability --out DIR`.

Runs, one after the other (about 12-17 min on the shared 2-core VM, depending on its load):
  1. `afo-hil faultmatrix --out DIR/faultmatrix --repeats 5`   (every fault kind, 5 gait phases)
  2. `python -m bench.fuzz --n 1000000 --out DIR/fuzz`          (10^6 inputs)
  3. `python -m bench.sigkill --runs 24`                        (SIGKILL durability: the controller killed,
     `... --sched-fifo 10` (the same under SCHED_FIFO)             its log writer finishes the file; and the
     `... --kill both`                                            controller killed with its writer)
  4. `python -m bench.bus_load --duration 60 --baseline 20 --probe`  (foreign-id flood; MCU and flooder in
     `... --sched-fifo 10`                                      their own processes at low priority; normal
                                                                scheduling (`--sched-fifo N` passes on) and
                                                                SCHED_FIFO 10 (`--bus-load-fifo`, 0: skip);
                                                                the probe names the cause of every stall)
  5. `python -m bench.reliability_figures`                      (DIR/figures/*.png, bus_load.png included)
Each step's last JSON line is saved as DIR/<step>.json; the last line printed here is one JSON object
with the headline of each step (the numbers RELIABILITY.md quotes). `--quick` runs a reduced form
(1 run per kind, 10^4 fuzz inputs, 3 kills per SIGKILL campaign, 10 s flood) in about 3 min.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _run(name: str, cmd: list[str], out: Path) -> dict:
    print(f"reliability: {name}: {' '.join(cmd[2:])}", file=sys.stderr, flush=True)
    t = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    (out / f"{name}.log").write_text(p.stdout + "\n--- stderr ---\n" + p.stderr)
    last = next((ln for ln in reversed(p.stdout.strip().splitlines()) if ln.startswith("{")), None)
    res = json.loads(last) if last else {}
    (out / f"{name}.json").write_text(json.dumps(res))
    return {"returncode": p.returncode, "wall_s": round(time.perf_counter() - t, 1), "result": res}


def _bus_load_headline(bl: dict) -> dict:
    """The flood phase of a `bench.bus_load` result: the load goal's items and what the stalls were."""
    flood = (bl.get("phases") or [{}])[-1]
    timing = flood.get("timing") or {}
    probe = flood.get("probe") or {}
    return {"ok": bl.get("ok"), "sched_fifo": bl.get("sched_fifo"), "flood_hz": flood.get("flood_hz_achieved"),
            "own_frames_lost": flood.get("own_frames_lost"), "control_rate_hz": flood.get("control_rate_hz"),
            "overruns": timing.get("overruns"), "period_error_max_us": (timing.get("period_error_us") or {}).get("max"),
            "faults_while_mcu_ran": flood.get("faults_while_mcu_ran"), "transitions": flood.get("transitions"),
            "load_avg_1min_before_after": flood.get("load_avg_1min_before_after"),
            "steal_s_during_phase": flood.get("steal_s_during_phase"),
            "stall_causes": probe.get("causes_of_recorded_stalls"),
            "mcu_missed_ticks": flood.get("mcu_missed")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.reliability", description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/reliability")
    ap.add_argument("--quick", action="store_true", help="reduced form (about 2 min)")
    ap.add_argument("--sched-fifo", type=int, default=0,
                    help="the first bus-load run under SCHED_FIFO (loop N, MCU N-1, flood N-2); 0: normal "
                         "scheduling, the shipped config")
    ap.add_argument("--bus-load-fifo", type=int, default=10,
                    help="a second bus-load run with the loop under SCHED_FIFO at this priority (as README "
                         "recommends for the orthosis PC); 0: no second run")
    a = ap.parse_args(argv)
    out = Path(a.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    py = [sys.executable, "-m"]
    q = a.quick
    steps = {}
    steps["faultmatrix"] = _run("faultmatrix", py + ["hil_sim.cli", "faultmatrix", "--out", str(out / "faultmatrix"),
                                                     "--repeats", "1" if q else "5"], out)
    fm = json.loads((out / "faultmatrix" / "fault_matrix.json").read_text()) if (out / "faultmatrix" / "fault_matrix.json").exists() else {}
    steps["fuzz"] = _run("fuzz", py + ["bench.fuzz", "--n", "10000" if q else "1000000", "--out", str(out / "fuzz")], out)
    kills = "3" if q else "24"
    steps["sigkill"] = _run("sigkill", py + ["bench.sigkill", "--runs", kills], out)
    steps["sigkill_fifo"] = _run("sigkill_fifo", py + ["bench.sigkill", "--runs", kills, "--sched-fifo", "10",
                                                       "--seed", "1"], out)
    steps["sigkill_both"] = _run("sigkill_both", py + ["bench.sigkill", "--runs", kills, "--kill", "both",
                                                       "--seed", "2"], out)
    bl_args = ["bench.bus_load", "--duration", "10" if q else "60", "--baseline", "5" if q else "20", "--probe"]
    steps["bus_load"] = _run("bus_load", py + bl_args + ["--sched-fifo", str(a.sched_fifo)], out)
    if a.bus_load_fifo > 0 and a.bus_load_fifo != a.sched_fifo:
        steps["bus_load_fifo"] = _run("bus_load_fifo", py + bl_args + ["--sched-fifo", str(a.bus_load_fifo)], out)
    steps["figures"] = _run("figures", py + ["bench.reliability_figures", "--matrix",
                                             str(out / "faultmatrix" / "fault_matrix.json"), "--sigkill",
                                             str(out / "sigkill.json"), "--sigkill-fifo",
                                             str(out / "sigkill_fifo.json"), "--sigkill-both",
                                             str(out / "sigkill_both.json"), "--out", str(out / "figures")]
                             + [a for name, label in (("bus_load", "normal scheduling"), ("bus_load_fifo", "SCHED_FIFO"))
                                if name in steps for a in ("--bus-load", f"{label}={out / (name + '.json')}")], out)
    kinds = fm.get("kinds", {})
    fz = steps["fuzz"]["result"]
    summary = {
        "bench": "reliability", "quick": q, "out": str(out),
        "faultmatrix": {
            "kinds": len(kinds),
            "meet_all": sorted(k for k, v in kinds.items() if v["detected"] and v["within_one_period"]
                               and v["latched"] and v["reason_logged"]
                               and (v["recovers_only_after_reset"] or not v["recovery_expected"])),
            "not_detected": sorted(k for k, v in kinds.items() if not v["detected"]),
            "crashes": sum(len(v["crashes"]) for v in kinds.values()),
        },
        "fuzz": {k: fz.get(k) for k in ("inputs", "unhandled", "crashes")},
        **{name: {k: steps[name]["result"].get(k) for k in (
            "runs", "all_open_with_mcap", "all_complete", "all_gap_free", "lost_handed_over_total",
            "lost_handed_over_max", "lost_frames_median", "lost_frames_max", "lost_chunks_median", "lost_chunks_max",
            "runs_losing_at_most_last_chunk")} for name in ("sigkill", "sigkill_fifo", "sigkill_both")},
        **{name: _bus_load_headline(steps[name]["result"]) for name in ("bus_load", "bus_load_fifo") if name in steps},
        "wall_s": {k: v["wall_s"] for k, v in steps.items()},
        "returncodes": {k: v["returncode"] for k, v in steps.items()},
    }
    print(json.dumps(summary))
    return 0 if summary["faultmatrix"]["crashes"] == 0 and not fz.get("unhandled") else 1


if __name__ == "__main__":
    sys.exit(main())
