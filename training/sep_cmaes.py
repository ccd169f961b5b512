"""Separable CMA-ES (Ros & Hansen 2008): the diagonal-covariance evolution strategy both Stage-1
teacher tuners use (`training.bc.tune_balance_teacher`, `training.stage1_teacher.tune`).

Minimises a cost over an n-vector in normalised units (the caller maps it to gains). The state is a plain
dict (JSON-safe lists) so a tuner can write it after each generation and resume from it; candidates of a
generation are drawn from ``seed + 1000 * gen``, so a resumed run draws what an uninterrupted one would.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def initial_state(n: int, sigma0: float) -> dict[str, Any]:
    """Generation 0: mean at the origin, step size `sigma0`, unit diagonal covariance, empty paths."""
    return {"gen": 0, "m": [0.0] * n, "sigma": float(sigma0), "C": [1.0] * n, "ps": [0.0] * n, "pc": [0.0] * n}


class SepCmaEs:
    """One sep-CMA-ES run of `popsize` candidates per generation, resumed from a state dict."""

    def __init__(self, n: int, popsize: int, state: dict[str, Any]):
        self.n, self.lam, self.mu = n, int(popsize), int(popsize) // 2
        w = np.log(self.mu + 0.5) - np.log(np.arange(1, self.mu + 1))
        self.w = w / w.sum()
        self.mueff = mueff = 1.0 / float(np.sum(self.w ** 2))
        self.cs = cs = (mueff + 2) / (n + mueff + 5)
        self.ds = 1 + 2 * max(0.0, np.sqrt((mueff - 1) / (n + 1)) - 1) + cs
        self.cc = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
        self.c1 = c1 = 2 / ((n + 1.3) ** 2 + mueff) * (n + 2) / 3
        self.cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff) * (n + 2) / 3)
        self.chi = np.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n * n))
        self.m, self.sigma = np.array(state["m"]), float(state["sigma"])
        self.C, self.ps, self.pc = np.array(state["C"]), np.array(state["ps"]), np.array(state["pc"])

    def ask(self, seed: int, gen: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Generation `gen`'s candidates: (z, y, x), each (popsize, n); x = m + sigma * sqrt(C) * z."""
        z = np.random.default_rng(seed + 1000 * gen).standard_normal((self.lam, self.n))
        y = z * np.sqrt(self.C)
        return z, y, self.m + self.sigma * y

    def tell(self, z: np.ndarray, y: np.ndarray, costs: Sequence[float], gen: int) -> None:
        """Update mean, paths, covariance and step size from generation `gen`'s costs (lower is better)."""
        cs, cc, mueff, chi, n = self.cs, self.cc, self.mueff, self.chi, self.n
        order = np.argsort(costs)[:self.mu]
        yw = self.w @ y[order]
        zw = self.w @ z[order]
        self.m = self.m + self.sigma * yw
        self.ps = (1 - cs) * self.ps + np.sqrt(cs * (2 - cs) * mueff) * zw
        hs = float(np.linalg.norm(self.ps) / np.sqrt(1 - (1 - cs) ** (2 * (gen + 1))) < (1.4 + 2 / (n + 1)) * chi)
        self.pc = (1 - cc) * self.pc + hs * np.sqrt(cc * (2 - cc) * mueff) * yw
        self.C = (1 - self.c1 - self.cmu) * self.C + self.c1 * self.pc ** 2 + self.cmu * (self.w @ (y[order] ** 2))
        self.sigma *= float(np.exp((cs / self.ds) * (np.linalg.norm(self.ps) / chi - 1)))

    def state(self) -> dict[str, Any]:
        """The resumable part of the state (merge into the tuner's dict)."""
        return {"m": self.m.tolist(), "sigma": self.sigma, "C": self.C.tolist(), "ps": self.ps.tolist(),
                "pc": self.pc.tolist()}


def save_state(path: str | Path, state: dict[str, Any]) -> None:
    """Write a tuner's state as JSON, atomically (a stop mid-write leaves the previous generation's file)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(".tmp")
    tmp.write_text(json.dumps(state, indent=1))
    tmp.replace(p)
