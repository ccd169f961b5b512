"""One-off: rebuild the SB3 SAC checkpoint of a float32 pi_human ONNX artifact from its weights.

The BC + DAgger run behind `training/reports/stage1_bc_balance/pi_human.onnx` (runs/stage1_bc_balance_v2,
git-ignored) was not kept; its actor's float32 weights are the ONNX initializers, bit for bit. This puts
them into a fresh SAC of the same architecture (37 -> [400, 300] ReLU -> 18, the Stage 1 config's SAC
block) so that `afo-export --precision float64` can export the same actor again with parity against torch:

    .venv/bin/python training/reports/stage1/recover_checkpoint.py \
        training/reports/stage1_bc_balance/pi_human.onnx runs/stage1_ship/recovered.zip
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
import onnx
import torch
from onnx import numpy_helper
from stable_baselines3 import SAC


class _Layout(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(37,), dtype=np.float32)  # as PlantStage1Env
    action_space = gym.spaces.Box(0.0, 1.0, shape=(18,), dtype=np.float32)


def main(src: str, dst: str) -> None:
    w = {i.name: numpy_helper.to_array(i) for i in onnx.load(src).graph.initializer}
    model = SAC("MlpPolicy", _Layout(), policy_kwargs={"net_arch": [400, 300], "activation_fn": torch.nn.ReLU},
                buffer_size=1, device="cpu", seed=0)
    sd = model.policy.actor.state_dict()
    for k in ("latent_pi.0.weight", "latent_pi.0.bias", "latent_pi.2.weight", "latent_pi.2.bias",
              "mu.weight", "mu.bias"):
        sd[k] = torch.as_tensor(w["actor." + k].copy())
    model.policy.actor.load_state_dict(sd)
    x = np.random.default_rng(0).uniform(-2, 2, (256, 37)).astype(np.float32)
    import onnxruntime as ort

    s = ort.InferenceSession(src, providers=["CPUExecutionProvider"])
    got = np.concatenate([s.run(None, {"observation": x[i:i + 1]})[0] for i in range(len(x))])
    err = float(np.abs(got - model.predict(x, deterministic=True)[0]).max())
    if not err < 1e-4:
        raise SystemExit(f"recovered actor differs from {src} by {err:.3g}")
    model.save(dst)
    print(f"wrote {dst}: actor of {src}, max |diff| {err:.3g} on 256 observations")


if __name__ == "__main__":
    main(*sys.argv[1:3])
