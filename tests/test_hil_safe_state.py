"""Every injected fault kind ends in the safe state (command 0, vented) within one control period of
the moment it becomes detectable; prints the table fault -> time to safe state."""

import math

import pytest

from hil_sim.demo import _peek_device_config, load_hil_config, resolve_policy, run_pass

T_INJECT = 0.3
DURATION = 0.6


@pytest.fixture(scope="module")
def setup():
    cfg = _peek_device_config()
    return load_hil_config(), resolve_policy(None, cfg)[0], cfg


def detection_bounds(cfg, hil):
    """Latest time (s after injection) by which each fault is detectable by the device or the MCU."""
    mcu_dt = 1.0 / hil.mcu.rate_hz
    s = cfg.safety
    frames_per_sample = 5
    e2e = math.ceil((s.e2e_error_budget + 1) / frames_per_sample) * mcu_dt
    return {
        "drop": s.stale_timeout_s + mcu_dt,
        "delay": s.stale_timeout_s + mcu_dt,
        "bus_off": s.stale_timeout_s + mcu_dt,
        "duplicate": e2e,
        "reorder": e2e + mcu_dt,
        "bad_crc": e2e,
        "counter_jump": e2e,
        "saturated_sensor": mcu_dt,
        "nan_code": mcu_dt,
        "mcu_reset": 0.0,                                     # the MCU vents as it reboots
        "heartbeat_loss": hil.mcu.heartbeat_timeout_s + 0.010 + mcu_dt,   # PC heartbeat every 10 ms
    }


FAULTS = {
    "drop": {},
    "delay": {"delay_s": 0.05},
    "duplicate": {},
    "reorder": {},
    "bad_crc": {},
    "counter_jump": {"jump": 3},
    "stuck_sensor": {"frame": "ENCODER"},
    "saturated_sensor": {"frame": "ENCODER"},
    "nan_code": {"frame": "FSR_RIGHT", "signal": "HeelCode"},
    "bus_off": {},
    "mcu_reset": {},
    "heartbeat_loss": {},
    "actuator_stuck": {},
}
#: Faults that leave every frame valid and in range: nothing on the device can see them yet.
UNDETECTABLE = {"stuck_sensor", "actuator_stuck"}


def test_each_fault_kind_reaches_the_safe_state(setup, tmp_path, capsys):
    hil, policy, cfg = setup
    hil = type(hil)(**{**hil.__dict__, "auto_reset_s": 0.0})
    period = 1.0 / cfg.rate_hz
    bounds = detection_bounds(cfg, hil)
    rows = []
    for kind, params in FAULTS.items():
        spec = {"kind": kind, "at": T_INJECT, "duration_s": 0.1, **params}
        from hil_sim.faults import parse_faults

        r = run_pass(kind, duration_s=DURATION, hil=hil, severity_pct=87.5, policy_path=policy,
                     faults=parse_faults([spec]), mode="lockstep", plant_kind="playback", assist=True,
                     log_path=None, seed=0)
        rec = r.faults[0]
        reason = next((t["reason"] for t in r.transitions if t["to"] == "FAULT"), "-")
        rows.append((kind, rec["injected_t"], rec["time_to_safe_s"], rec["device_safe_t"], rec["mcu_vented_t"],
                     bounds.get(kind), reason))
    with capsys.disabled():
        print("\n\nfault              inject_s  to_safe_ms  bound_ms  by      reason")
        for kind, t0, tts, dev, mcu, bound, reason in rows:
            by = "-" if tts is None else ("device" if dev is not None and (mcu is None or dev <= mcu) else "mcu")
            print(f"{kind:<18} {t0:8.3f}  {'never' if tts is None else f'{tts * 1e3:8.1f}':>10}  "
                  f"{'-' if bound is None else f'{(bound + period) * 1e3:6.1f}':>8}  {by:<7} {reason[:60]}")
    for kind, _t0, tts, _dev, _mcu, bound, _reason in rows:
        if kind in UNDETECTABLE:
            continue
        assert tts is not None, f"{kind}: never reached the safe state"
        assert tts <= bound + period + 1e-9, f"{kind}: safe after {tts * 1e3:.1f} ms > {(bound + period) * 1e3:.1f} ms"
