"""Plausibility checks on sensor values that are valid and in range but cannot be right.

`StuckEncoderDetector`: the orthosis encoder is stuck (a frozen reading, a slipped magnet, a firmware
that repeats its last value) when its angle stays bit-identical for `window_s` while the right foot's
measured load changes by more than `load_change_bw` body weights in that time: the wearer is walking,
so the orthosis joint must move. While the foot is unloaded (swing) or the wearer stands still, nothing
is concluded. Pure and clock-injected (integer ns); about 0.3 us per sample.
"""

from __future__ import annotations

from typing import Optional

__all__ = ["ActuatorVentDetector", "StuckEncoderDetector", "stuck_reason"]


class StuckEncoderDetector:
    """`update(t_ns, angle_rad, grf_r_n)` per consistent sample; returns the reason once stuck, else None."""

    __slots__ = ("_angle", "_bw", "_hi", "_lo", "_since", "load_change_bw", "window_ns")

    def __init__(self, body_weight_n: float, window_s: float = 0.1, load_change_bw: float = 0.1) -> None:
        if not (body_weight_n > 0 and window_s > 0 and load_change_bw > 0):
            raise ValueError("body_weight_n, window_s and load_change_bw must be > 0")
        self._bw = body_weight_n
        self.window_ns = int(window_s * 1e9)
        self.load_change_bw = load_change_bw
        self._angle: Optional[float] = None
        self._since = 0
        self._lo = self._hi = 0.0

    def update(self, t_ns: int, angle_rad: float, grf_r_n: float) -> Optional[str]:
        if angle_rad != self._angle:
            self._angle = angle_rad
            self._since = t_ns
            self._lo = self._hi = grf_r_n
            return None
        if grf_r_n < self._lo:
            self._lo = grf_r_n
        elif grf_r_n > self._hi:
            self._hi = grf_r_n
        held = t_ns - self._since
        change = (self._hi - self._lo) / self._bw
        if held >= self.window_ns and change > self.load_change_bw:
            return stuck_reason(angle_rad, held, change)
        return None


def stuck_reason(angle_rad: float, held_ns: int, change_bw: float) -> str:
    """The fault reason of a stuck encoder (`StuckEncoderDetector`; the fused step kernel words it so too)."""
    return (f"sensor stuck: orthosis encoder at {angle_rad:.4f} rad for {held_ns * 1e-6:.0f} ms while the "
            f"right foot load changed by {change_bw:.2f} BW")


class ActuatorVentDetector:
    """The actuator does not vent (a valve stuck open, a kinked exhaust): the cable force stays above
    `max_vented_force_n` although the device has commanded ~0 (activation <= `off_command`, or Valve 0)
    for `window_s`, longer than the actuator's dead time + pressure decay. A valve stuck *closed* (no
    force when asked) is harmless and not checked here. `update(t_ns, command, valve, cable_force_n)`
    per period with the command sent in the previous period; returns the reason once, else None."""

    __slots__ = ("_off_since", "max_vented_force_n", "off_command", "window_ns")

    def __init__(self, max_vented_force_n: float = 100.0, window_s: float = 0.3, off_command: float = 0.05) -> None:
        if not (max_vented_force_n > 0 and window_s > 0 and off_command >= 0):
            raise ValueError("max_vented_force_n and window_s must be > 0, off_command >= 0")
        self.max_vented_force_n = max_vented_force_n
        self.window_ns = int(window_s * 1e9)
        self.off_command = off_command
        self._off_since: Optional[int] = None

    def update(self, t_ns: int, command: float, valve: int, cable_force_n: float) -> Optional[str]:
        if valve and command > self.off_command:
            self._off_since = None
            return None
        if self._off_since is None:
            self._off_since = t_ns
            return None
        off = t_ns - self._off_since
        if off >= self.window_ns and cable_force_n > self.max_vented_force_n:
            return (f"actuator not venting: cable force {cable_force_n:.0f} N > {self.max_vented_force_n:g} N "
                    f"{off * 1e-6:.0f} ms after the command went to ~0 (valve stuck?)")
        return None
