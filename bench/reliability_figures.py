"""Figures for RELIABILITY.md from the full runs' outputs (no new measurement):

    python -m bench.reliability_figures --matrix out/faultmatrix/fault_matrix.json \\
        --sigkill sigkill.json --out docs/reliability

`--sigkill` is the last JSON line of `python -m bench.sigkill`. Writes `fault_matrix.png` (time to the
safe state per fault kind and run, with the moment each became detectable) and `sigkill.png` (frames
lost per killed run, in chunks). Prints one JSON object naming the files.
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


def sigkill_figure(res: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in res["rows"] if "error" not in r]
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.bar([r["run"] for r in rows], [r["lost_chunks"] for r in rows], color="tab:blue")
    ax.axhline(1.0, color="tab:red", lw=1, ls="--", label="one 64 KiB chunk")
    ax.set_xlabel("run (SIGKILL at a random moment)")
    ax.set_ylabel("frames lost / frames per chunk")
    ax.set_title(f"SIGKILL: {len(rows)} runs, lost frames median {res['lost_frames_median']}, max {res['lost_frames_max']}")
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.reliability_figures", description=__doc__.split("\n")[0])
    ap.add_argument("--matrix", required=True)
    ap.add_argument("--sigkill", required=True)
    ap.add_argument("--out", default="docs/reliability")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    files = [str(fault_matrix_figure(json.loads(Path(a.matrix).read_text()), out / "fault_matrix.png")),
             str(sigkill_figure(json.loads(Path(a.sigkill).read_text().strip().splitlines()[-1]), out / "sigkill.png"))]
    print(json.dumps({"figures": files}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
