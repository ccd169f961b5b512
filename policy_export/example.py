"""Untrained-but-valid example policy artifacts: a real SB3 SAC on a tiny Box env with the canonical
observation layout, 0 training steps, exported through the normal exporter.

For tests and for running the device / demo before trained policies exist. The contract marks them
``extra.untrained = true``; their output is meaningless as assistance.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from policy_export.contract import (
    DEFAULT_CONTROL_PERIOD_S,
    ObservationSpec,
    canonical_action,
    canonical_observations,
)
from policy_export.export import ExportReport, export_sac
from policy_export.parity import nominal_range

ORTHOSIS_NET_ARCH = (16, 16)  # Table II, Stage 2
HUMAN_EXAMPLE_NET_ARCH = (64, 64)  # smaller than Table II's (400, 300): examples must be quick to build


def make_layout_env(stage: str, observations: Sequence[ObservationSpec] | None = None):
    """A gymnasium env with the stage's observation and action spaces (random dynamics, never trained)."""
    import gymnasium as gym

    specs = tuple(observations) if observations is not None else canonical_observations(stage)
    action = canonical_action(stage)
    lo = np.array([nominal_range(s)[0] for s in specs], dtype=np.float32)
    hi = np.array([nominal_range(s)[1] for s in specs], dtype=np.float32)

    class LayoutEnv(gym.Env):
        metadata: dict = {"render_modes": []}

        def __init__(self) -> None:
            self.observation_space = gym.spaces.Box(lo, hi, dtype=np.float32)
            self.action_space = gym.spaces.Box(
                np.array(action.low, np.float32), np.array(action.high, np.float32), dtype=np.float32
            )

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return self.observation_space.sample(), {}

        def step(self, a):
            return self.observation_space.sample(), 0.0, False, False, {}

    return LayoutEnv()


def make_untrained_sac(stage: str = "orthosis", seed: int = 0, net_arch: Sequence[int] | None = None):
    """A real SB3 SAC model for the stage's layout with freshly initialised weights (0 training steps)."""
    from stable_baselines3 import SAC

    arch = list(net_arch or (ORTHOSIS_NET_ARCH if stage == "orthosis" else HUMAN_EXAMPLE_NET_ARCH))
    env = make_layout_env(stage)
    return SAC("MlpPolicy", env, policy_kwargs={"net_arch": arch}, buffer_size=1_000, seed=seed, device="cpu",
               verbose=0)


def generate_example_artifact(
    out: str | Path,
    stage: str = "orthosis",
    *,
    seed: int = 0,
    severity: float = 87.5,
    control_period_s: float = DEFAULT_CONTROL_PERIOD_S,
    net_arch: Sequence[int] | None = None,
    checkpoint_out: str | Path | None = None,
    batched: bool = False,
    vecnormalize=None,
) -> ExportReport:
    """Build an untrained SAC for ``stage``, save it (to ``checkpoint_out`` or a temp zip), export it to
    ``out`` with the normal exporter (full parity checks) and return the export report."""
    model = make_untrained_sac(stage, seed, net_arch)
    with tempfile.TemporaryDirectory() as td:
        ckpt = Path(checkpoint_out) if checkpoint_out is not None else Path(td) / f"untrained_{stage}_sac.zip"
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        model.save(ckpt)
        return export_sac(
            ckpt,
            out,
            stage=stage,
            severity=severity if stage == "orthosis" else 0.0,
            control_period_s=control_period_s,
            vecnormalize=vecnormalize,
            batched=batched,
            seed=seed,
            untrained=True,
            extra={"note": "UNTRAINED example: random initial SAC weights, for tests and dry runs only"},
        )
