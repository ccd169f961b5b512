"""Gait-cycle plots of a HIL run (in the spirit of the paper's Fig. 6-10): ankle angle, assistive
torque, pHRI and right vertical GRF, mean +- 1 sd over the gait cycles of a run (0 % = right heel
strike), assisted vs. unassisted vs. the healthy reference."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil_sim.plant import GaitTable

PHASE_BINS = 101


def split_cycles(trace: dict[str, np.ndarray], key: str, bins: int = PHASE_BINS) -> np.ndarray:
    """(cycles, bins) array of `key` resampled on gait phase 0..1 for every complete gait cycle."""
    phase = trace["phase"]
    if phase.size < 3:
        return np.zeros((0, bins))
    starts = np.nonzero(np.diff(phase) < -0.5)[0] + 1      # phase wraps at each right heel strike
    grid = np.linspace(0.0, 1.0, bins)
    out = []
    for a, b in zip(starts[:-1], starts[1:]):
        ph, y = phase[a:b], trace[key][a:b]
        if ph.size > 10:
            out.append(np.interp(grid, ph, y))
    return np.asarray(out).reshape(-1, bins)


def _band(ax, cycles: np.ndarray, label: str, color: str, scale: float = 1.0, style: str = "-") -> None:
    if cycles.shape[0] == 0:
        return
    x = np.linspace(0, 100, cycles.shape[1])
    m, s = cycles.mean(axis=0) * scale, cycles.std(axis=0) * scale
    ax.plot(x, m, style, color=color, label=f"{label} (n={cycles.shape[0]})")
    ax.fill_between(x, m - s, m + s, color=color, alpha=0.2, linewidth=0)


def gait_cycle_plots(assisted: dict[str, np.ndarray], unassisted: dict[str, np.ndarray] | None,
                     table: GaitTable, out_dir: Path) -> list[Path]:
    """Write ankle_angle.png, assist_torque.png, phri.png, grf.png to `out_dir`; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    paths = []
    x_ref = np.linspace(0, 100, table.ankle.size)
    bw = float(np.median(assisted["body_weight"])) if assisted["t"].size else table.body_weight

    def finish(fig, ax, name: str, ylabel: str, title: str) -> None:
        ax.set_xlabel("gait cycle (%)")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        fig.tight_layout()
        p = out_dir / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(x_ref, np.degrees(table.ankle), "--", color="tab:orange", label="reference (healthy)")
    _band(ax, split_cycles(assisted, "ankle"), "assisted", "tab:green", np.degrees(1.0))
    if unassisted is not None:
        _band(ax, split_cycles(unassisted, "ankle"), "unassisted", "tab:red", np.degrees(1.0), ":")
    finish(fig, ax, "ankle_angle.png", "right ankle angle (deg, dorsiflexion +)", "Ankle angle R")

    fig, ax = plt.subplots(figsize=(6, 4))
    _band(ax, split_cycles(assisted, "assist_torque"), "assistive torque", "tab:blue")
    ax2 = ax.twinx()
    _band(ax2, split_cycles(assisted, "command"), "command (0..1)", "tab:gray", 1.0, ":")
    ax2.set_ylabel("actuator command")
    if ax2.get_legend_handles_labels()[0]:
        ax2.legend(fontsize=8, loc="lower right")
    finish(fig, ax, "assist_torque.png", "torque (N*m, plantarflexion -)", "Assistive torque and orthosis action")

    fig, ax = plt.subplots(figsize=(6, 4))
    _band(ax, split_cycles(assisted, "cuff_fx"), "pHRI x (normal)", "tab:purple", 1.0 / bw)
    _band(ax, split_cycles(assisted, "cuff_fy"), "pHRI y (along shank)", "tab:brown", 1.0 / bw)
    finish(fig, ax, "phri.png", "interaction force (BW)", "pHRI at the cuff (orthosis frame)")

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(x_ref, table.grf_r[:, 1] / table.body_weight, "--", color="tab:orange", label="reference")
    _band(ax, split_cycles(assisted, "grf_r_v"), "assisted", "tab:green", 1.0 / bw)
    if unassisted is not None:
        _band(ax, split_cycles(unassisted, "grf_r_v"), "unassisted", "tab:red", 1.0 / bw, ":")
    finish(fig, ax, "grf.png", "vertical GRF R (BW)", "Ground reaction force, right")
    return paths
