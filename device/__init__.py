"""AFO device controller (runs on the orthosis PC).

Light on import: importing `device` loads nothing heavy (no torch, no mujoco, not even numpy);
the submodules are imported where used: `device.config`, `device.loop`, `device.cli`, ...
"""

__all__: list[str] = []
