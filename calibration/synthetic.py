"""Synthetic device logs with known sensor errors, in the MCAP layout of INTERFACES.md section 5.

Used by tests and the benchmark. The "true" walk follows the reference profiles (with per-cycle
duration and amplitude variation); the sensors see it through injected errors:
- encoder: ``si = (true - angle_offset) / angle_scale`` (so calibration should find that scale/offset),
  quantised to 2*pi/16384 rad;
- FSR: the saturating law with a true ``F_half`` and zero code differing from the nominal ones;
- load cell: cable force = gain * first-order lag (tau) of the command delayed by ``delay_s``.
Missed steps are FSR drop-outs over a whole stance phase (the heel strike is lost).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from calibration.reference import ReferenceProfiles, load_reference
from calibration.signals import FSR_F_HALF_N, first_order_lowpass, fsr_code

ENC_LSB = 2.0 * np.pi / 16384


@dataclass(frozen=True)
class SyntheticTrialConfig:
    """Trial and injected sensor parameters (SI units)."""

    duration_s: float = 60.0
    rate_hz: float = 1000.0
    control_period_s: float = 0.01
    seed: int = 0
    standing_s: float = 4.0             # quiet standing at the start (0: none)
    cycle_s: float = 1.15
    cycle_jitter: float = 0.03          # relative std of cycle durations
    amplitude_jitter: float = 0.03      # relative std of per-cycle profile amplitude
    missed_steps: int = 2
    body_weight_n: float = 780.0
    angle_scale: float = 1.15
    angle_offset: float = -0.03
    angle_noise_rad: float = 0.002
    fsr_f_half_n: float = 520.0
    fsr_zero_heel: int = 40
    fsr_zero_fore: int = 25
    fsr_noise_code: float = 2.0
    left_fsr: bool = False
    assist: bool = True
    delay_s: float = 0.085
    tau_s: float = 0.045
    actuator_gain_n: float = 240.0
    actuator_offset_n: float = 8.0
    force_noise_n: float = 2.0


@dataclass(frozen=True)
class SyntheticTruth:
    """Ground truth of a synthetic trial: the true observation profiles' time series."""

    t: np.ndarray
    ankle_angle: np.ndarray     # rad
    grf_r_bw: np.ndarray        # BW
    grf_l_bw: np.ndarray        # BW
    encoder_si: np.ndarray      # rad, what the encoder reports
    walking: np.ndarray         # bool per sample


def _heel_share(stance_pos: np.ndarray) -> np.ndarray:
    """Fraction of the foot load on the heel sensor over stance (0 = heel strike, 1 = toe off)."""
    return np.clip(1.0 - stance_pos / 0.55, 0.0, 1.0)


def generate_signals(cfg: SyntheticTrialConfig, ref: ReferenceProfiles | None = None):
    """All sample-rate signals of a trial: (truth, sensors dict, action times, commands)."""
    ref = ref or load_reference()  # the profiles the calibration fits against, unless given
    rng = np.random.default_rng(cfg.seed)
    dt = 1.0 / cfg.rate_hz
    n = int(round(cfg.duration_s * cfg.rate_hz))
    t = np.arange(n) * dt
    walk_t = t - cfg.standing_s
    n_cyc = int(cfg.duration_s / cfg.cycle_s) + 3
    durs = cfg.cycle_s * (1.0 + cfg.cycle_jitter * rng.standard_normal(n_cyc))
    starts = np.concatenate(([0.0], np.cumsum(durs)))
    amp = 1.0 + cfg.amplitude_jitter * rng.standard_normal(n_cyc)
    walking = walk_t >= 0.0
    k = np.clip(np.searchsorted(starts, walk_t, side="right") - 1, 0, n_cyc - 1)
    phase = np.where(walking, (walk_t - starts[k]) / durs[k], 0.0)
    pct = phase * 100.0
    prof = ref.profiles
    ang = np.interp(pct, ref.percent, prof["ankle_angle_r"]) * amp[k]
    grf_r = np.interp(pct, ref.percent, prof["grf_r_vertical"]) * amp[k]
    grf_l = np.interp(pct, ref.percent, prof["grf_l_vertical"]) * amp[k]
    stand_angle = 0.02
    ang = np.where(walking, ang, stand_angle)
    grf_r = np.where(walking, grf_r, 0.5)
    grf_l = np.where(walking, grf_l, 0.5)
    true_angle = ang + cfg.angle_noise_rad * rng.standard_normal(n)
    enc = np.round(((true_angle - cfg.angle_offset) / cfg.angle_scale) / ENC_LSB) * ENC_LSB

    stance_frac = 0.64
    stance_pos = np.where(walking, np.clip(phase / stance_frac, 0.0, 1.0), 0.5)
    share = np.where(walking, _heel_share(stance_pos), 0.5)
    fr = grf_r * cfg.body_weight_n
    # missed steps: the right insole reads nothing for one whole stance phase
    drop = np.zeros(n, dtype=bool)
    if cfg.missed_steps:
        usable = np.arange(3, max(4, int((cfg.duration_s - cfg.standing_s) / cfg.cycle_s) - 3))
        for c in rng.choice(usable, size=min(cfg.missed_steps, usable.size), replace=False):
            drop |= walking & (k == c) & (phase < stance_frac + 0.05)
    fr_seen = np.where(drop, 0.0, fr)

    def codes(force: np.ndarray, zero: int) -> np.ndarray:
        c = fsr_code(force, zero, cfg.fsr_f_half_n) + cfg.fsr_noise_code * rng.standard_normal(n)
        return np.clip(np.round(c), 0, 4095)

    sensors = {
        "EncCount": enc,
        "FSR_RIGHT.HeelCode": codes(fr_seen * share, cfg.fsr_zero_heel),
        "FSR_RIGHT.ForeCode": codes(fr_seen * (1.0 - share), cfg.fsr_zero_fore),
    }
    if cfg.left_fsr:
        fl = grf_l * cfg.body_weight_n
        phase_l = np.mod(phase + 0.5, 1.0)
        share_l = np.where(walking, _heel_share(np.clip(phase_l / stance_frac, 0, 1)), 0.5)
        sensors["FSR_LEFT.HeelCode"] = codes(fl * share_l, cfg.fsr_zero_heel)
        sensors["FSR_LEFT.ForeCode"] = codes(fl * (1.0 - share_l), cfg.fsr_zero_fore)

    # controller: a push-off pulse each cycle, published every control period (zero-order hold)
    step = int(round(cfg.control_period_s * cfg.rate_hz))
    ctrl_idx = np.arange(0, n, step)
    level = rng.uniform(0.6, 1.0, n_cyc)
    ph_c = phase[ctrl_idx]
    u_ctrl = np.where(walking[ctrl_idx] & (ph_c > 0.30) & (ph_c < 0.52), level[k[ctrl_idx]], 0.0)
    if not cfg.assist:
        u_ctrl[:] = 0.0
    u = np.repeat(u_ctrl, step)[:n]
    d = int(round(cfg.delay_s * cfg.rate_hz))
    ud = np.concatenate((np.zeros(d), u[: n - d])) if d else u
    y = first_order_lowpass(ud, float(np.exp(-dt / cfg.tau_s)))
    sensors["LcCode"] = np.round(
        (cfg.actuator_gain_n * y + cfg.actuator_offset_n + cfg.force_noise_n * rng.standard_normal(n)) / 1e-4
    ) * 1e-4
    truth = SyntheticTruth(t, true_angle, grf_r, grf_l, enc, walking)
    return truth, sensors, t[ctrl_idx], u_ctrl


def expected_grf_scale(cfg: SyntheticTrialConfig, body_weight_used_n: float) -> float:
    """Scale mapping nominal-law GRF / body_weight_used into true BW for this trial."""
    return cfg.fsr_f_half_n * body_weight_used_n / (FSR_F_HALF_N * cfg.body_weight_n)


def _schema(fields: dict[str, str]) -> bytes:
    return json.dumps({"type": "object", "properties": {k: {"type": v} for k, v in fields.items()}}).encode()


def write_synthetic_log(path: str | Path, cfg: SyntheticTrialConfig = SyntheticTrialConfig(),
                        ref: ReferenceProfiles | None = None, compression: str = "zstd",
                        chunk_size: int = 1 << 20) -> SyntheticTruth:
    """Write a synthetic trial as an MCAP device log; returns the ground truth.

    ``compression`` (zstd | lz4 | none) and ``chunk_size`` (bytes) choose the MCAP chunking; the device
    logger writes uncompressed 64 KiB chunks.
    """
    truth, sensors, at, u = generate_signals(cfg, ref)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    names = list(sensors)
    cols = [sensors[k] for k in names]
    t = truth.t
    n = t.size
    sample_ids = np.arange(n) % 4096
    with open(p, "wb") as f:
        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        w = Writer(f, compression=kinds[compression], chunk_size=chunk_size)
        w.start(profile="", library="afo-calibration synthetic")
        sid = w.register_schema("afo.Sensors", "jsonschema",
                                _schema({"t_mono": "number", "sample_id": "integer", **{k: "number" for k in names}}))
        aid = w.register_schema("afo.Action", "jsonschema",
                                _schema({"t_mono": "number", "sample_id": "integer", "raw": "number", "command": "number"}))
        oid = w.register_schema("afo.Observation", "jsonschema",
                                _schema({"t_mono": "number", "sample_id": "integer", "values": "array", "names": "array"}))
        ch_s = w.register_channel("/sensors", "json", sid)
        ch_a = w.register_channel("/action", "json", aid)
        ch_o = w.register_channel("/observation", "json", oid)
        rows = np.column_stack(cols)
        obs_names = ["ankle_angle_r", "ankle_velocity_r", "orthosis_angle", "orthosis_velocity",
                     "grf_r_vertical", "grf_r_horizontal", "grf_l_vertical", "grf_l_horizontal"]
        ai = np.searchsorted(t, at)
        j = 0
        for i in range(n):
            ts = int(round(t[i] * 1e9))
            msg = {"t_mono": float(t[i]), "sample_id": int(sample_ids[i])}
            msg.update(zip(names, rows[i].tolist()))
            w.add_message(ch_s, ts, json.dumps(msg).encode(), ts)
            while j < ai.size and ai[j] == i:
                tc = ts  # the command is stamped with its sample time
                w.add_message(ch_a, tc, json.dumps({"t_mono": float(at[j]), "sample_id": int(sample_ids[i]),
                                                    "raw": float(u[j]), "command": float(u[j])}).encode(), tc)
                vals = [float(truth.encoder_si[i]), 0.0, float(truth.encoder_si[i]), 0.0, 0.0, 0.0, 0.0, 0.0]
                w.add_message(ch_o, tc, json.dumps({"t_mono": float(at[j]), "sample_id": int(sample_ids[i]),
                                                    "values": vals, "names": obs_names}).encode(), tc)
                j += 1
        w.finish()
    return truth
