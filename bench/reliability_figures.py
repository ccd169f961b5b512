"""Figures for RELIABILITY.md from the full runs' outputs (no new measurement):

    python -m bench.reliability_figures --matrix out/faultmatrix/fault_matrix.json \\
        --sigkill sigkill.json --out docs/reliability

`--sigkill` is the last JSON line of `python -m bench.sigkill`. Writes `fault_matrix.png` (time to the
safe state per fault kind and run, with the moment each became detectable) and `sigkill.png` (frames
lost per killed run, in chunks); with `--bus-load LABEL=FILE` (repeatable; `python -m bench.bus_load
--probe` JSON) also `bus_load.png`: every stalled control period of each run's flood phase (time into
the phase vs. how long the period took), coloured by the probe's cause, and the FAULT, if any. Prints
one JSON object naming the files.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def fault_matrix_figure(report: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = list(report["kinds"])
    fig, ax = plt.subplots(figsize=(9, 5.5))
    for i, kind in enumerate(kinds):
        rows = [c for c in report["cases"] if c["kind"] == kind]
        for c in rows:
            tts, det = c["time_to_safe_ms"], c["detectable_after_ms"]
            if c.get("condition_arose") is False:     # e.g. a valve stuck while vented: nothing to detect
                ax.plot([500], [i], marker="s", color="lightgray", ms=7)
                continue
            if tts is None:
                ax.plot([500], [i], marker="x", color="tab:red", ms=9)
                continue
            ax.plot([max(tts, 0.3)], [i], marker="o", color="tab:blue", alpha=0.7)
            if det is not None:
                ax.plot([max(det, 0.3)], [i], marker="|", color="black", ms=12)
    ax.set_yticks(range(len(kinds)), kinds)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlim(0.25, 700)
    ax.set_xlabel("ms after injection (log scale; 0 drawn at 0.3)")
    ax.set_title("Fault matrix: safe state (o, each run) vs detectable (|); x = never; grey = nothing to detect")
    ax.grid(True, axis="x", which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def sigkill_figure(runs: list[tuple[str, dict]], path: Path) -> Path:
    """One group of bars per campaign (label, last JSON line of bench.sigkill): frames lost end to end
    per run, in chunks; for controller-only kills also the frames the logging lost (handed over - in
    the file)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(runs), 1, figsize=(8, 2.6 * len(runs) + 0.6), squeeze=False)
    for ax, (label, res) in zip(axes[:, 0], runs):
        rows = [r for r in res["rows"] if "error" not in r]
        x = [r["run"] for r in rows]
        ax.bar(x, [r["lost_chunks"] or 0 for r in rows], color="tab:blue", width=0.8,
               label="lost end to end (MCU sent - in the file; includes frames still on the bus)")
        per_chunk = [r.get("rx_frames_per_chunk") or 0 for r in rows]
        handed = [r.get("lost_handed_over") for r in rows]
        if any(h is not None for h in handed):
            ax.plot(x, [(h or 0) / c if c else 0 for h, c in zip(handed, per_chunk)], "o", color="tab:green",
                    label="lost by the logging (handed over - in the file)")
        ax.axhline(1.0, color="tab:red", lw=1, ls="--", label="one 64 KiB chunk")
        ax.set_ylabel("frames / chunk")
        extra = "" if res.get("lost_handed_over_max") is None else (
            f", handed over - logged max {res['lost_handed_over_max']}")
        ax.set_title(f"{label}: {len(rows)} runs, lost frames median {res['lost_frames_median']}, "
                     f"max {res['lost_frames_max']}{extra}", fontsize=9)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("run (SIGKILL at a random moment)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _last_json(path: str) -> dict:
    return json.loads(Path(path).read_text().strip().splitlines()[-1])


_CAUSE_COLOURS = {"preempted": "tab:orange", "host steal": "tab:red", "blocked": "tab:purple",
                  "page faults": "tab:brown", "own CPU": "tab:green"}


def bus_load_figure(runs: list[tuple[str, dict]], path: Path) -> Path:
    """One row per run: the flood phase's stalled periods (probe events) and its first FAULT."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bench.bus_load import StallProbe

    fig, ax = plt.subplots(figsize=(10, 0.45 * len(runs) + 2.6))
    seen: set = set()
    for i, (_label, res) in enumerate(runs):
        phase = (res.get("phases") or [{}])[-1]
        period_ms = 1e3 / float(phase.get("control_rate_target_hz") or 500.0)
        for ev in (phase.get("probe") or {}).get("events", []):
            cause = StallProbe.cause(ev, period_ms)
            if cause.startswith("none"):
                continue
            key = "off CPU (vCPU not run)" if cause.startswith("off CPU") else cause
            colour = _CAUSE_COLOURS.get(key, "tab:gray")
            ax.scatter([ev["t_s"]], [i], s=8 + 6 * min(ev["wall_ms"], 40), color=colour, alpha=0.55,
                       label=None if key in seen else key, edgecolors="none")
            seen.add(key)
        for t, state, _reason in phase.get("transitions") or []:
            if state == "FAULT" and phase.get("faults_while_mcu_ran"):
                ax.plot([t], [i], marker="X", color="black", ms=11, label=None if "FAULT" in seen else "FAULT")
                seen.add("FAULT")
                break
    ax.set_yticks(range(len(runs)), [label for label, _ in runs])
    ax.set_xlabel("time into the flood phase (s, from the controller's first period); marker size: how long the period took")
    ax.set_title("bus load: stalled control periods (> 3 ms or overrun) and their cause (bench.bus_load --probe)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18 - 0.6 / (len(runs) + 2)), ncol=6, fontsize=8)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.reliability_figures", description=__doc__.split("\n")[0])
    ap.add_argument("--matrix", required=True)
    ap.add_argument("--sigkill", required=True, help="bench.sigkill JSON (controller killed)")
    ap.add_argument("--sigkill-fifo", default=None, help="bench.sigkill --sched-fifo JSON (optional)")
    ap.add_argument("--sigkill-both", default=None, help="bench.sigkill --kill both JSON (optional)")
    ap.add_argument("--bus-load", action="append", default=[], metavar="LABEL=FILE",
                    help="bench.bus_load --probe JSON of one run, with its row label (repeatable)")
    ap.add_argument("--out", default="docs/reliability")
    a = ap.parse_args(argv)
    runs = []
    for item in a.bus_load:
        label, sep, file = item.partition("=")
        if not sep or not file:
            ap.error(f"--bus-load wants LABEL=FILE, got {item!r}")
        runs.append((label, _last_json(file)))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    files = [str(fault_matrix_figure(json.loads(Path(a.matrix).read_text()), out / "fault_matrix.png")),
             str(sigkill_figure(
                 [(label, _last_json(p)) for label, p in (
                     ("controller SIGKILLed, normal scheduling", a.sigkill),
                     ("controller SIGKILLed, SCHED_FIFO", a.sigkill_fifo),
                     ("controller and log writer SIGKILLed together", a.sigkill_both)) if p],
                 out / "sigkill.png"))]
    if runs:
        files.append(str(bus_load_figure(runs, out / "bus_load.png")))
    print(json.dumps({"figures": files}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
