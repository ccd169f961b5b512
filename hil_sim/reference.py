"""Reference gait of the healthy subject (OpenSim gait10dof18musc example pipeline).

Loads the OpenSim storage files (IK / CMC kinematics, CMC excitations, measured GRF), cuts one gait
cycle from right heel strike to the next right heel strike (detected on the measured right vertical
GRF), makes it exactly periodic and represents it by periodic cubic splines, so that the reference can
be evaluated at any time (three cycles make up the nominal 'extended' reference; beyond that it simply
repeats, with the pelvis advancing at the mean walking speed).

Units and frames: angles in rad, angular velocities in rad/s, translations in m, forces in N.
Joint names and sign conventions are those of the model (OpenSim coordinate names; the MuJoCo
conversion keeps them): ankle dorsiflexion +, knee flexion -, hip flexion +, pelvis_tx forward,
pelvis_ty up. GRF vectors are [horizontal (forward +), vertical (up +)].
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEFAULT_REFERENCE_DIR = Path(__file__).resolve().parent / "assets" / "gait10dof18musc" / "reference"

#: Kinematic coordinates of the reference, in storage-file order.
COORDINATES: tuple[str, ...] = (
    "pelvis_tilt", "pelvis_tx", "pelvis_ty",
    "hip_flexion_r", "knee_angle_r", "ankle_angle_r",
    "hip_flexion_l", "knee_angle_l", "ankle_angle_l",
    "lumbar_extension",
)
#: Rotational coordinates (stored in degrees when the file says inDegrees=yes).
ROTATIONAL = frozenset(c for c in COORDINATES if c not in ("pelvis_tx", "pelvis_ty"))
#: The 18 muscles, right leg then left leg (model actuator order).
MUSCLES: tuple[str, ...] = tuple(
    f"{m}_{s}" for s in ("r", "l")
    for m in ("hamstrings", "bifemsh", "glut_max", "iliopsoas", "rect_fem", "vasti", "gastroc", "soleus", "tib_ant")
)
#: The 6 leg joints tracked by the human imitation reward (Eq. 3-4) plus pelvis tilt.
TRACKED_JOINTS: tuple[str, ...] = (
    "pelvis_tilt", "hip_flexion_r", "knee_angle_r", "ankle_angle_r",
    "hip_flexion_l", "knee_angle_l", "ankle_angle_l",
)
MOMENTS: tuple[str, ...] = (
    "hip_flexion_r", "knee_angle_r", "ankle_angle_r", "hip_flexion_l", "knee_angle_l", "ankle_angle_l",
)


class ReferenceDataError(ValueError):
    """A reference file is missing, malformed or lacks a needed column."""


@dataclass(frozen=True)
class Storage:
    """One OpenSim storage table: `time` (s) and `columns` name -> values, as stored (no unit change)."""

    name: str
    in_degrees: bool
    time: np.ndarray
    columns: dict[str, np.ndarray]

    def column(self, name: str) -> np.ndarray:
        try:
            return self.columns[name]
        except KeyError:
            raise ReferenceDataError(
                f"{self.name}: no column {name!r}; columns are {sorted(self.columns)}"
            ) from None


def read_storage(path: str | Path) -> Storage:
    """Parse an OpenSim .sto/.mot file: header up to `endheader`, then a tab table, first column time."""
    path = Path(path)
    if not path.is_file():
        raise ReferenceDataError(f"reference file {path} not found; pass reference_dir= pointing at the "
                                 "gait10dof18musc/reference folder")
    lines = path.read_text().splitlines()
    in_degrees = False
    for i, line in enumerate(lines):
        s = line.strip()
        if s.lower().startswith("indegrees="):
            in_degrees = s.split("=", 1)[1].strip().lower() == "yes"
        if s.lower() == "endheader":
            header_end = i
            break
    else:
        raise ReferenceDataError(f"{path}: no 'endheader' line; is this an OpenSim storage file?")
    names = [n.strip() for n in lines[header_end + 1].split("\t") if n.strip()]
    rows = [ln.split() for ln in lines[header_end + 2:] if ln.strip()]
    try:
        table = np.array(rows, dtype=float)
    except ValueError as exc:
        raise ReferenceDataError(f"{path}: non-numeric or ragged table ({exc})") from None
    if table.ndim != 2 or table.shape[1] != len(names):
        raise ReferenceDataError(f"{path}: {len(names)} column names but table shape {table.shape}")
    if names[0].lower() != "time":
        raise ReferenceDataError(f"{path}: first column is {names[0]!r}, expected 'time'")
    cols = {n: table[:, j] for j, n in enumerate(names)}
    return Storage(name=path.name, in_degrees=in_degrees, time=table[:, 0], columns=cols)


def coordinate_values(storage: Storage, names: Sequence[str] = COORDINATES) -> np.ndarray:
    """Columns of a kinematics storage in SI (rad or m): array (len(time), len(names))."""
    out = np.empty((storage.time.size, len(names)))
    for j, n in enumerate(names):
        v = storage.column(n)
        out[:, j] = np.deg2rad(v) if (storage.in_degrees and n in ROTATIONAL) else v
    return out


# ----------------------------------------------------------------------------- periodic cubic spline
class PeriodicCubicSpline:
    """Periodic cubic spline through (t_i, y_i), i = 0..n-1, with period T = t_n - t_0 (y_n := y_0).

    Pure numpy (C2 continuous, periodic). `y` may be 2-D (n, k): k channels share the knots.
    """

    def __init__(self, t: np.ndarray, y: np.ndarray, period: float):
        t = np.asarray(t, dtype=float)
        y = np.asarray(y, dtype=float)
        if y.ndim == 1:
            y = y[:, None]
        n = t.size
        if n < 4 or y.shape[0] != n:
            raise ValueError("need at least 4 knots and one value per knot")
        if not np.all(np.diff(t) > 0) or period <= t[-1] - t[0]:
            raise ValueError("knots must increase strictly and lie within one period")
        self.t0 = float(t[0])
        self.period = float(period)
        self.knots = np.append(t, t[0] + period)
        h = np.diff(self.knots)                       # n intervals
        yy = np.vstack([y, y[:1]])
        slope = np.diff(yy, axis=0) / h[:, None]      # n
        # Second derivatives M_i (i = 0..n-1), cyclic system:
        # h_{i-1} M_{i-1} + 2 (h_{i-1} + h_i) M_i + h_i M_{i+1} = 6 (s_i - s_{i-1})
        a = np.zeros((n, n))
        for i in range(n):
            hp, hc = h[i - 1], h[i]
            a[i, (i - 1) % n] += hp
            a[i, i] += 2.0 * (hp + hc)
            a[i, (i + 1) % n] += hc
        rhs = 6.0 * (slope - np.roll(slope, 1, axis=0))
        m = np.linalg.solve(a, rhs)
        m = np.vstack([m, m[:1]])
        self._h = h
        self._y = yy
        self._m = m
        self.channels = y.shape[1]

    def __call__(self, t: float | np.ndarray, derivative: int = 0) -> np.ndarray:
        """Value (derivative 0), slope (1) or curvature (2) at time(s) t; shape (..., channels)."""
        tt = self.t0 + np.mod(np.asarray(t, dtype=float) - self.t0, self.period)
        i = np.clip(np.searchsorted(self.knots, tt, side="right") - 1, 0, self._h.size - 1)
        h = self._h[i][..., None]
        a = (self.knots[i + 1][..., None] - tt[..., None])
        b = (tt[..., None] - self.knots[i][..., None])
        m0, m1 = self._m[i], self._m[i + 1]
        y0, y1 = self._y[i], self._y[i + 1]
        if derivative == 0:
            return (m0 * a**3 + m1 * b**3) / (6 * h) + (y0 / h - m0 * h / 6) * a + (y1 / h - m1 * h / 6) * b
        if derivative == 1:
            return (-m0 * a**2 + m1 * b**2) / (2 * h) - (y0 / h - m0 * h / 6) + (y1 / h - m1 * h / 6)
        if derivative == 2:
            return (m0 * a + m1 * b) / h
        raise ValueError("derivative must be 0, 1 or 2")


# ----------------------------------------------------------------------------- gait events
def heel_strikes(time: np.ndarray, vertical_force: np.ndarray, threshold_n: float = 20.0) -> np.ndarray:
    """Times (s) where the vertical GRF rises through `threshold_n`, linearly interpolated."""
    f = np.asarray(vertical_force, dtype=float)
    up = np.nonzero((f[:-1] < threshold_n) & (f[1:] >= threshold_n))[0]
    frac = (threshold_n - f[up]) / (f[up + 1] - f[up])
    return time[up] + frac * (time[up + 1] - time[up])


def _make_periodic(t: np.ndarray, y: np.ndarray, t0: float, t1: float, n_knots: int,
                   linear_channels: Sequence[int] = ()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resample y on [t0, t1) at n_knots uniform points, removing the end mismatch by a linear ramp.

    Channels in `linear_channels` (pelvis_tx) are split into mean rate * (t - t0) + periodic residual.
    Returns (knots, periodic values, mean rate per channel (0 for others)).
    """
    knots = t0 + (t1 - t0) * np.arange(n_knots) / n_knots
    grid = np.append(knots, t1)
    vals = np.column_stack([np.interp(grid, t, y[:, j]) for j in range(y.shape[1])])
    s = (grid - t0) / (t1 - t0)
    rate = np.zeros(y.shape[1])
    mismatch = vals[-1] - vals[0]
    for j in linear_channels:
        rate[j] = mismatch[j] / (t1 - t0)
    vals = vals - np.outer(s, mismatch)            # ends now equal; linear channels lose their ramp
    return knots, vals[:-1], rate


# ----------------------------------------------------------------------------- the reference
@dataclass(frozen=True)
class ReferenceSample:
    """The reference at one instant. Arrays follow COORDINATES / MUSCLES / MOMENTS order."""

    time: float                  # s
    phase: float                 # 0..1, 0 = right heel strike
    q: np.ndarray                # rad / m
    qd: np.ndarray               # rad/s / m/s
    qdd: np.ndarray              # rad/s^2 / m/s^2
    pelvis_velocity: float       # forward pelvis speed, m/s
    excitations: np.ndarray      # CMC excitations 0..1 (18)
    grf_r: np.ndarray            # measured [horizontal, vertical] N, right foot
    grf_l: np.ndarray            # same, left foot
    moments: np.ndarray          # inverse-dynamics joint moments N*m (MOMENTS order)

    def joint(self, name: str) -> float:
        return float(self.q[COORDINATES.index(name)])

    def joint_velocity(self, name: str) -> float:
        return float(self.qd[COORDINATES.index(name)])


class ReferenceGait:
    """One healthy gait cycle as periodic splines; evaluate with `at(t)` or `at_phase(phase)`.

    kinematics: 'cmc' (CMC q, the default: consistent with the CMC excitations) or 'ik'.
    Time t = 0 is the right heel strike; the nominal extended reference spans `n_cycles` cycles.
    """

    def __init__(self, reference_dir: str | Path = DEFAULT_REFERENCE_DIR, kinematics: str = "cmc",
                 n_knots: int = 100, n_cycles: int = 3, grf_threshold_n: float = 20.0):
        d = Path(reference_dir)
        if kinematics not in ("cmc", "ik"):
            raise ReferenceDataError(f"kinematics must be 'cmc' or 'ik', got {kinematics!r}")
        self.kinematics = kinematics
        self.n_cycles = n_cycles
        grf = read_storage(d / "subject01_walk_grf.mot")
        strikes = heel_strikes(grf.time, grf.column("ground_force_vy"), grf_threshold_n)
        kin = read_storage(d / ("walk_subject_Kinematics_q.sto" if kinematics == "cmc" else "subject01_walk_IK.mot"))
        ctrl = read_storage(d / "walk_subject_controls.sto")
        ident = read_storage(d / "subject01_walk_ID.sto")
        lo = max(kin.time[0], ctrl.time[0], ident.time[0])
        hi = min(kin.time[-1], ctrl.time[-1], ident.time[-1])
        inside = strikes[(strikes >= lo) & (strikes <= hi)]
        if inside.size < 2:
            raise ReferenceDataError(f"need two right heel strikes inside [{lo:.3f}, {hi:.3f}] s, found {inside}")
        self.t_start, self.t_end = float(inside[0]), float(inside[1])
        self.period = self.t_end - self.t_start
        self.duration = n_cycles * self.period
        t0, t1 = self.t_start, self.t_end

        q = coordinate_values(kin)
        tx = COORDINATES.index("pelvis_tx")
        knots, qv, rate = _make_periodic(kin.time, q, t0, t1, n_knots, linear_channels=[tx])
        self._q = PeriodicCubicSpline(knots - t0, qv, self.period)
        self._rate = rate
        self.mean_speed = float(rate[tx])

        exc = np.column_stack([ctrl.column(m) for m in MUSCLES])
        knots, ev, _ = _make_periodic(ctrl.time, exc, t0, t1, n_knots)
        self._exc = PeriodicCubicSpline(knots - t0, ev, self.period)

        mom = np.column_stack([ident.column(f"{m}_moment") for m in MOMENTS])
        knots, mv, _ = _make_periodic(ident.time, mom, t0, t1, n_knots)
        self._mom = PeriodicCubicSpline(knots - t0, mv, self.period)

        g = np.column_stack([grf.column(c) for c in
                             ("ground_force_vx", "ground_force_vy", "1_ground_force_vx", "1_ground_force_vy")])
        # GRF has sharp contact edges: periodic linear interpolation on the raw 600 Hz samples.
        sel = (grf.time >= t0) & (grf.time < t1)
        self._grf_t = np.append(grf.time[sel] - t0, self.period)
        g_cycle = g[sel]
        self._grf = np.vstack([g_cycle, g_cycle[:1]])
        self.body_weight_n = float(np.mean(g_cycle[:, 1] + g_cycle[:, 3]))

        self.coordinates = COORDINATES
        self.muscles = MUSCLES

    # -- lookup -------------------------------------------------------------------------------------
    def phase(self, t: float | np.ndarray) -> float | np.ndarray:
        """Gait phase 0..1 at time t (s since the first right heel strike); periodic for any t."""
        return np.mod(np.asarray(t, dtype=float), self.period) / self.period

    def q(self, t: float) -> np.ndarray:
        """Coordinates at time t (rad / m); pelvis_tx advances at the mean speed over cycles."""
        return self._q(t) + self._rate * t

    def qd(self, t: float) -> np.ndarray:
        return self._q(t, 1) + self._rate

    def qdd(self, t: float) -> np.ndarray:
        return self._q(t, 2)

    def excitations(self, t: float) -> np.ndarray:
        return np.clip(self._exc(t), 0.0, 1.0)

    def grf(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Measured ([horizontal, vertical] right, same left) in N at time t."""
        tt = float(np.mod(t, self.period))
        row = np.array([np.interp(tt, self._grf_t, self._grf[:, j]) for j in range(4)])
        return row[:2], row[2:]

    def at(self, t: float) -> ReferenceSample:
        """Everything at time t (s since right heel strike)."""
        qd = self.qd(t)
        gr, gl = self.grf(t)
        return ReferenceSample(
            time=float(t), phase=float(self.phase(t)), q=self.q(t), qd=qd, qdd=self.qdd(t),
            pelvis_velocity=float(qd[COORDINATES.index("pelvis_tx")]), excitations=self.excitations(t),
            grf_r=gr, grf_l=gl, moments=self._mom(t),
        )

    def at_phase(self, phase: float, cycle: int = 0) -> ReferenceSample:
        """The reference at gait phase 0..1 of cycle `cycle` (0-based)."""
        if not np.isfinite(phase):
            raise ValueError(f"phase must be a finite number in [0, 1), got {phase}")
        return self.at((cycle + float(np.mod(phase, 1.0))) * self.period)

    def index(self, name: str) -> int:
        return COORDINATES.index(name)
