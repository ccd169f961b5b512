"""The physics plant seen by the MCU emulator (INTERFACES.md §2), and a fast kinematic playback plant.

`Plant` is the protocol every simulator implements (the MuJoCo plant in `hil_sim.physics_plant`, the
`ReferencePlaybackPlant` here). `SensorTruth` is what the sensor models turn into raw CAN codes.

Units: SI throughout (s, rad, rad/s, N, N*m). Angles: dorsiflexion positive, plantarflexion negative.
Cuff forces are in the orthosis local frame of the paper's Fig. 2 (x normal to the cuff, y along the
shank). Vertical GRFs point up; `grf_r` / `grf_l` are [horizontal (forward +), vertical (up +)].
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

#: moving muscle path points of the MuJoCo plant (`MujocoPlant(path_points=)`, `plant.path_points` in the
#: HIL config, `env.path_points` in training): "kinematic" = moved by their OpenSim couplings
#: (hil_sim.path_points; MujocoPlant's default), "joints" = the conversion's slide joints
PATH_POINT_MODES: tuple[str, ...] = ("joints", "kinematic")


@dataclass(frozen=True)
class SensorTruth:
    """Noise-free physical quantities at one instant (SI; see the module docstring for frames)."""

    time: float                     # s since reset
    orthosis_angle: float           # rad, orthosis joint, plantarflexion negative
    orthosis_velocity: float        # rad/s
    ankle_angle_r: float            # rad, human right ankle, dorsiflexion +
    ankle_velocity_r: float         # rad/s
    cable_force: float              # N, actuator cable tension (>= 0)
    cuff_fx: float                  # N, pHRI normal to the cuff (orthosis frame)
    cuff_fy: float                  # N, pHRI along the shank (orthosis frame)
    cuff_mz: float                  # N*m, pHRI moment about the cuff z axis
    grf_r_heel: float               # N, vertical, right heel
    grf_r_fore: float               # N, vertical, right forefoot
    grf_l_heel: float               # N, vertical, left heel
    grf_l_fore: float               # N, vertical, left forefoot
    grf_r: tuple[float, float]      # N, right foot [horizontal, vertical]
    grf_l: tuple[float, float]      # N, left foot [horizontal, vertical]
    assist_torque: float            # N*m about the orthosis joint (plantarflexion negative)
    body_weight: float              # N
    gait_phase: float               # 0..1, 0 = right heel strike
    fallen: bool


@runtime_checkable
class Plant(Protocol):
    """A simulated human + orthosis advanced in fixed physics steps of `dt` seconds."""

    dt: float
    time: float

    def reset(self, seed: int | None = None) -> None: ...

    def set_actuator_command(self, u: float) -> None: ...

    def vent(self) -> None: ...

    def step(self, n: int = 1) -> None: ...

    def truth(self) -> SensorTruth: ...


# ----------------------------------------------------------------------------- pneumatic actuator
@dataclass(frozen=True)
class ActuatorParams:
    """Pneumatic artificial muscle pulling the heel lever through a steel cable.

    delay_s: valve + contraction dead time; time_constant_s: first-order pressure build-up;
    max_force_n: cable tension at activation 1; moment_arm_m: cable lever about the orthosis joint.
    """

    delay_s: float = 0.08
    time_constant_s: float = 0.05
    max_force_n: float = 600.0
    moment_arm_m: float = 0.10

    def __post_init__(self) -> None:
        if self.delay_s < 0 or self.time_constant_s <= 0 or self.max_force_n <= 0 or self.moment_arm_m <= 0:
            raise ValueError(f"actuator parameters must be positive (delay may be 0), got {self}")


class PneumaticActuator:
    """Dead time followed by first-order activation dynamics; `vent()` empties it immediately.

    Advanced with `step(dt)`; the command is a valve activation 0..1 (values outside are clipped,
    NaN counts as 0 so a bad number can never pressurise the actuator).
    """

    def __init__(self, params: ActuatorParams, dt: float):
        self.params = params
        self.dt = dt
        self._n_delay = max(0, int(round(params.delay_s / dt)))
        self._alpha = 1.0 - math.exp(-dt / params.time_constant_s)
        self.reset()

    def reset(self) -> None:
        self._pipe: deque[float] = deque([0.0] * self._n_delay)
        self._u = 0.0
        self.activation = 0.0

    def command(self, u: float) -> None:
        u = float(u)
        self._u = 0.0 if not math.isfinite(u) else min(1.0, max(0.0, u))

    def vent(self) -> None:
        self._u = 0.0
        self._pipe = deque([0.0] * self._n_delay)
        self.activation = 0.0

    def step(self) -> None:
        if self._n_delay:
            self._pipe.append(self._u)
            u = self._pipe.popleft()
        else:
            u = self._u
        self.activation += (u - self.activation) * self._alpha

    @property
    def force(self) -> float:
        """Cable tension, N."""
        return self.params.max_force_n * self.activation

    @property
    def torque(self) -> float:
        """Assistive torque about the orthosis joint, N*m (plantarflexion negative)."""
        return -self.params.moment_arm_m * self.force


# ----------------------------------------------------------------------------- playback plant
@dataclass(frozen=True)
class PlaybackParams:
    """Parameters of the kinematic playback plant.

    severity_pct: right soleus weakness (percent of its force lost; the paper's 75 / 87.5 / 93.75).
    soleus_share: fraction of the healthy ankle plantarflexion moment the soleus provides.
    The ankle deviates from the reference as a mass-spring-damper (inertia_kgm2, stiffness_nm_per_rad,
    damping_nms_per_rad) driven by the missing soleus moment plus the orthosis assist torque.
    cuff_lever_m: joint-to-cuff distance; the assist torque reacts there as a normal force
    (cuff_fx = torque / lever) with a shear share (cuff_fy = -shear_ratio * cuff_fx) and a moment
    (cuff_mz = mz_ratio * torque). strap_compliance_rad_per_nm: orthosis angle lags the ankle under load.
    heel_until / fore_from: stance-progress fractions where the vertical load moves heel -> forefoot.
    """

    dt: float = 0.0005
    severity_pct: float = 87.5
    soleus_share: float = 0.55
    inertia_kgm2: float = 0.05
    stiffness_nm_per_rad: float = 400.0
    damping_nms_per_rad: float = 8.0
    cuff_lever_m: float = 0.25
    shear_ratio: float = 0.5
    mz_ratio: float = 0.05
    strap_compliance_rad_per_nm: float = 0.0004
    heel_until: float = 0.15
    fore_from: float = 0.55
    grf_threshold_n: float = 20.0
    actuator: ActuatorParams = field(default_factory=ActuatorParams)
    reference_dir: str | None = None

    def __post_init__(self) -> None:
        if not (0.0 <= self.severity_pct <= 100.0):
            raise ValueError(f"severity_pct must be in [0, 100], got {self.severity_pct}")
        if self.dt <= 0 or self.dt > 0.005:
            raise ValueError(f"physics dt must be in (0, 0.005] s, got {self.dt}")
        if not (0.0 <= self.heel_until < self.fore_from <= 1.0):
            raise ValueError("need 0 <= heel_until < fore_from <= 1")


@dataclass(frozen=True)
class GaitTable:
    """One right gait cycle (right heel strike to the next) sampled uniformly every `step` seconds.

    Arrays have n + 1 entries (the last repeats the first) so linear interpolation wraps cleanly.
    """

    period: float
    step: float
    ankle: np.ndarray          # rad
    ankle_vel: np.ndarray      # rad/s
    ankle_moment: np.ndarray   # N*m, inverse dynamics (plantarflexion negative)
    grf_r: np.ndarray          # (n+1, 2) N [horizontal, vertical]
    grf_l: np.ndarray          # (n+1, 2)
    heel_share_r: np.ndarray   # 0..1 share of the right vertical load on the heel
    heel_share_l: np.ndarray
    body_weight: float         # N

    def ankle_at_phase(self, phase: np.ndarray | float) -> np.ndarray:
        """Reference right ankle angle (rad) at gait phase(s) 0..1."""
        grid = np.linspace(0.0, 1.0, self.ankle.size)
        return np.interp(np.mod(phase, 1.0), grid, self.ankle)


def _stance_progress(contact: np.ndarray) -> np.ndarray:
    """For a periodic boolean contact series, the 0..1 progress through each stance (0 in swing)."""
    n = contact.size
    tiled = np.concatenate([contact, contact, contact])
    out = np.zeros(3 * n)
    i = 0
    while i < 3 * n:
        if tiled[i]:
            j = i
            while j < 3 * n and tiled[j]:
                j += 1
            length = j - i
            out[i:j] = np.arange(length) / max(1, length - 1)
            i = j
        else:
            i += 1
    return out[n:2 * n]


def _heel_share(progress: np.ndarray, contact: np.ndarray, heel_until: float, fore_from: float) -> np.ndarray:
    share = np.clip((fore_from - progress) / (fore_from - heel_until), 0.0, 1.0)
    return np.where(contact, share, 0.5)


def load_gait_table(params: PlaybackParams, step: float = 0.001) -> GaitTable:
    """The periodic right-cycle table from the reference gait (`hil_sim.reference.ReferenceGait`, IK
    kinematics, inverse-dynamics moments, measured GRF). Cached per reference folder and parameters;
    the arrays are read-only."""
    return _gait_table(params.reference_dir or "", params.grf_threshold_n, params.heel_until, params.fore_from, step)


@functools.lru_cache(maxsize=8)
def _gait_table(reference_dir: str, threshold_n: float, heel_until: float, fore_from: float,
                step: float) -> GaitTable:
    from hil_sim import reference as ref

    ref_dir = Path(reference_dir) if reference_dir else ref.DEFAULT_REFERENCE_DIR
    gait = ref.ReferenceGait(ref_dir, kinematics="ik", grf_threshold_n=threshold_n)
    period = gait.period
    n = int(round(period / step))
    step = period / n
    ia = ref.COORDINATES.index("ankle_angle_r")
    im = ref.MOMENTS.index("ankle_angle_r")
    rows = [gait.at(k * step) for k in range(n + 1)]          # k = n wraps onto k = 0
    ankle = np.array([r.q[ia] for r in rows])
    ankle_vel = np.array([r.qd[ia] for r in rows])
    moment = np.array([r.moments[im] for r in rows])
    g = np.array([np.concatenate([r.grf_r, r.grf_l]) for r in rows])
    contact_r = g[:-1, 1] > threshold_n
    contact_l = g[:-1, 3] > threshold_n
    hr = _heel_share(_stance_progress(contact_r), contact_r, heel_until, fore_from)
    hl = _heel_share(_stance_progress(contact_l), contact_l, heel_until, fore_from)
    mask = np.column_stack([np.append(contact_r, contact_r[0])] * 2 + [np.append(contact_l, contact_l[0])] * 2)
    g = np.where(mask, g, 0.0)
    arrays = dict(ankle=ankle, ankle_vel=ankle_vel, ankle_moment=moment, grf_r=g[:, :2].copy(),
                  grf_l=g[:, 2:].copy(), heel_share_r=np.append(hr, hr[0]), heel_share_l=np.append(hl, hl[0]))
    for a in arrays.values():
        a.setflags(write=False)
    return GaitTable(period=period, step=step, body_weight=float(gait.body_weight_n), **arrays)


class ReferencePlaybackPlant:
    """Kinematic playback of the reference gait with a pneumatic actuator and a simple pHRI model.

    No MuJoCo: the right ankle follows the healthy reference plus a deviation driven by the missing
    soleus moment (severity) and the orthosis assist torque. GRFs are the measured ones, split into
    heel / forefoot by stance progress. Fast enough to run at 1 kHz in tests and benchmarks.
    """

    def __init__(self, params: PlaybackParams | None = None, table: GaitTable | None = None):
        self.params = params or PlaybackParams()
        self.dt = self.params.dt
        self.table = table or load_gait_table(self.params)
        self.actuator = PneumaticActuator(self.params.actuator, self.dt)
        # Lists of floats: per-step lookups stay in pure Python (no numpy scalar overhead).
        t = self.table
        self._ankle = t.ankle.tolist()
        self._ankle_vel = t.ankle_vel.tolist()
        weak = self.params.severity_pct / 100.0 * self.params.soleus_share
        self._deficit = (weak * np.maximum(0.0, -t.ankle_moment)).tolist()   # dorsiflexing, N*m
        self._grf = np.column_stack([t.grf_r, t.grf_l, t.heel_share_r, t.heel_share_l]).tolist()
        self.reset()

    # -- Plant protocol --------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        self.seed = seed
        self.time = 0.0
        self._steps = 0
        self._dev = 0.0
        self._dev_vel = 0.0
        self.actuator.reset()

    def set_actuator_command(self, u: float) -> None:
        self.actuator.command(u)

    def vent(self) -> None:
        self.actuator.vent()

    def step(self, n: int = 1) -> None:
        p = self.params
        dt = self.dt
        k, c, inertia = p.stiffness_nm_per_rad, p.damping_nms_per_rad, p.inertia_kgm2
        for _ in range(n):
            self.actuator.step()
            i, f = self._index(self.time)
            deficit = self._deficit[i] + f * (self._deficit[i + 1] - self._deficit[i])
            acc = (deficit + self.actuator.torque - k * self._dev - c * self._dev_vel) / inertia
            self._dev_vel += acc * dt
            self._dev += self._dev_vel * dt
            self._steps += 1
            self.time = self._steps * dt

    def truth(self) -> SensorTruth:
        p = self.params
        i, f = self._index(self.time)
        ankle = self._lerp(self._ankle, i, f) + self._dev
        ankle_vel = self._lerp(self._ankle_vel, i, f) + self._dev_vel
        a, b = self._grf[i], self._grf[i + 1]
        rh, rv, lh, lv, sr, sl = (x + f * (y - x) for x, y in zip(a, b))
        torque = self.actuator.torque
        fx = torque / p.cuff_lever_m
        return SensorTruth(
            time=self.time,
            orthosis_angle=ankle + p.strap_compliance_rad_per_nm * torque,
            orthosis_velocity=ankle_vel,
            ankle_angle_r=ankle,
            ankle_velocity_r=ankle_vel,
            cable_force=self.actuator.force,
            cuff_fx=fx,
            cuff_fy=-p.shear_ratio * fx,
            cuff_mz=p.mz_ratio * torque,
            grf_r_heel=rv * sr, grf_r_fore=rv * (1.0 - sr),
            grf_l_heel=lv * sl, grf_l_fore=lv * (1.0 - sl),
            grf_r=(rh, rv), grf_l=(lh, lv),
            assist_torque=torque,
            body_weight=self.table.body_weight,
            gait_phase=(self.time % self.table.period) / self.table.period,
            fallen=False,
        )

    # -- helpers ---------------------------------------------------------------------------------
    def _index(self, t: float) -> tuple[int, float]:
        x = (t % self.table.period) / self.table.step
        i = int(x)
        n = len(self._ankle) - 1
        if i >= n:
            return n - 1, 1.0
        return i, x - i

    @staticmethod
    def _lerp(arr: list[float], i: int, f: float) -> float:
        return arr[i] + f * (arr[i + 1] - arr[i])
