"""Pneumatic artificial-muscle actuator of the orthosis: dead time, contraction lag, Hill activation.

Signal chain per physics step of dt seconds (valve command u in 0..1 at the MCU):

1. pure delay of `delay_s` (valve switching + air transport), a FIFO of round(delay_s / dt) samples;
2. first-order contraction (pressure build-up) with time constant `contraction_time_constant_s`;
3. Hill-type activation dynamics (as in Thelen 2003 / MuJoCo muscles): excitation e -> activation a,
   da/dt = (e - a) / tau, tau = tau_act * (0.5 + 1.5 a) when rising, tau_deact / (0.5 + 1.5 a) falling;
4. cable tension F = max_force * a (N), pulling the heel lever (`hil_sim.orthosis`).

`vent()` opens the valve to atmosphere: command, delay line and all states go to zero at once (the
defined safe state). A non-finite command counts as 0 so a bad number can never pressurise it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class PneumaticParams:
    """Actuator parameters (s, N). Defaults match the calibration defaults of INTERFACES.md §4."""

    max_force: float = 800.0
    delay_s: float = 0.08
    contraction_time_constant_s: float = 0.05
    activation_time_constant_s: float = 0.01
    deactivation_time_constant_s: float = 0.04

    def __post_init__(self) -> None:
        if not (self.max_force > 0 and math.isfinite(self.max_force)):
            raise ValueError(f"max_force must be a positive force in N, got {self.max_force}")
        if not (self.delay_s >= 0 and math.isfinite(self.delay_s)):
            raise ValueError(f"delay_s must be >= 0 s, got {self.delay_s}")
        for name in ("contraction_time_constant_s", "activation_time_constant_s", "deactivation_time_constant_s"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be > 0 s, got {v}")


class PneumaticActuator:
    """Discrete-time actuator advanced by `step()` once per physics step of `dt` seconds."""

    def __init__(self, params: PneumaticParams, dt: float):
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        self.params = params
        self.dt = float(dt)
        self._n = int(round(params.delay_s / dt))
        self._alpha = 1.0 - math.exp(-dt / params.contraction_time_constant_s)
        self.reset()

    def reset(self) -> None:
        """Empty actuator, zero command."""
        self._fifo = [0.0] * self._n
        self._head = 0
        self._u = 0.0
        self.excitation = 0.0     # contraction state, 0..1
        self.activation = 0.0     # 0..1

    def command(self, u: float) -> None:
        """Valve command 0..1 (clipped; NaN/inf -> 0)."""
        u = float(u)
        self._u = min(1.0, max(0.0, u)) if math.isfinite(u) else 0.0

    def vent(self) -> None:
        """Pressure to zero now: command, delay line and states cleared."""
        self.reset()

    def step(self) -> float:
        """Advance one dt; returns the normalised cable force (activation) 0..1."""
        if self._n:
            u = self._fifo[self._head]
            self._fifo[self._head] = self._u
            self._head = (self._head + 1) % self._n
        else:
            u = self._u
        e = self.excitation + (u - self.excitation) * self._alpha
        self.excitation = e
        a = self.activation
        p = self.params
        if e > a:
            tau = p.activation_time_constant_s * (0.5 + 1.5 * a)
        else:
            tau = p.deactivation_time_constant_s / (0.5 + 1.5 * a)
        a += (e - a) * (1.0 - math.exp(-self.dt / tau))
        self.activation = min(1.0, max(0.0, a))
        return self.activation

    @property
    def force(self) -> float:
        """Cable tension, N (>= 0)."""
        return self.params.max_force * self.activation
