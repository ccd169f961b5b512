"""Reduced fault matrix (issue 9) in CI: every fault kind against the real controller, once each.

The full form is `afo-hil faultmatrix --out DIR` (5 runs per kind at different gait phases); its table
is in RELIABILITY.md. Per kind: the safe state within one control period of the fault becoming
detectable, latched after the fault is gone, back to RUNNING only after the explicit reset, the reason
read back from the MCAP file with the mcap library, every received frame logged (or counted as dropped).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil_sim.fault_matrix import ALL_KINDS, NO_RECOVERY, MatrixOptions, run_matrix

#: Rule-based kinds whose condition may not arise in a given run (a valve stuck while vented pulls
#: nothing: there is nothing to detect); the full matrix injects at 5 gait phases.
MAY_NOT_ARISE = {"actuator_stuck"}


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("faultmatrix")
    opts = MatrixOptions(repeats=1, t_inject_s=0.3, fault_s=0.05, hold_s=0.1, tail_s=0.55)
    rep = run_matrix(out, opts)
    rep["_out"] = out
    return rep


def test_report_files_and_every_kind(report, capsys):
    out = report["_out"]
    doc = json.loads((out / "fault_matrix.json").read_text())
    assert set(doc["kinds"]) == set(ALL_KINDS) and len(ALL_KINDS) == 16
    md = (out / "fault_matrix.md").read_text()
    with capsys.disabled():
        print("\n" + md)
    for kind in ALL_KINDS:
        assert f"| {kind} " in md


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_fault_kind(report, kind):
    k = report["kinds"][kind]
    if kind in MAY_NOT_ARISE and k["runs_evaluated"] == 0:
        pytest.skip(f"{kind}: the detectable condition never arose in this run (see the full matrix)")
    if kind == "overrun_burst":
        case = next(c for c in report["cases"] if c["kind"] == kind)
        if any("before injection" in n for n in case["notes"]):
            pytest.skip(f"the machine overran on its own before the injection, 3 times: {case['notes']}")
    assert not k["crashes"], k["crashes"]
    assert k["detected"], f"{kind}: never reached the safe state"
    assert k["within_one_period"], f"{kind}: {k['safe_after_detectable_ms_max']} ms after it was detectable"
    assert k["latched"], f"{kind}: left FAULT without a reset"
    if kind in NO_RECOVERY:
        assert not k["recovers_only_after_reset"]
    else:
        assert k["recovers_only_after_reset"], f"{kind}: not RUNNING again after the explicit reset"
    assert k["reason_logged"], f"{kind}: the MCAP log does not show the reason {k['reason']!r}"
    assert k["log_complete"]
    assert k["frames_received"] == k["frames_logged"] + k["frames_dropped"]
    if kind != "log_disk_full":
        assert k["frames_dropped"] == 0


def test_disk_full_log_keeps_the_reason_and_its_footer(report):
    case = next(c for c in report["cases"] if c["kind"] == "log_disk_full")
    assert case["logged_reason"].startswith("log write failed: disk full")
    assert case["log_complete"] and case["frames_dropped"] > 0


def test_actuator_stuck_pressurised_is_caught(tmp_path):
    """The valve sticks while the actuator pulls: the first gait phase (of the full matrix's five) where
    that happens must end in the latched safe state with the reason logged, and recover after reset."""
    from hil_sim.fault_matrix import run_lockstep_case

    # a policy that pulls through most of the cycle (the stand-in-trained moderate one), so the valve
    # sticks pressurised; the shipped default pulls rarely and may never give the condition
    pulling = str(Path(__file__).resolve().parents[1] / "device" / "policies" / "orthosis_w87.5.onnx")
    for k in range(5):
        res = run_lockstep_case("actuator_stuck", tmp_path,
                                MatrixOptions(hold_s=0.2, tail_s=0.5, policy=pulling), repeat=k)
        if res.condition_arose:
            break
    else:
        pytest.fail("the pulling policy never pulled at the five injection phases: nothing was detectable")
    d = res.as_dict()
    assert d["within_one_period"] and d["latched"] and d["recovers_only_after_reset"] and d["reason_logged"]
    assert d["logged_reason"].startswith("actuator not venting")
