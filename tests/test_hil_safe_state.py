"""Every injected fault kind ends in the safe state (command 0, vented) within one control period of
the moment it becomes detectable; prints the table fault -> time to safe state."""


import pytest

from hil_sim.demo import _peek_device_config, load_hil_config, resolve_policy, run_pass
from hil_sim.fault_matrix import detectable_after_s

T_INJECT = 0.3
DURATION = 0.6


@pytest.fixture(scope="module")
def setup():
    cfg = _peek_device_config()
    return load_hil_config(), resolve_policy(None, cfg)[0], cfg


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
    bounds = {k: detectable_after_s(k, cfg, hil, FAULTS[k]) for k in FAULTS}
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
