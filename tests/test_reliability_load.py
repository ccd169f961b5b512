"""Short forms of the load and SIGKILL benches (issue 9); the full runs are `python -m bench.bus_load`
(>= 4000 foreign frames/s for 60 s) and `python -m bench.sigkill` (24 kills), see RELIABILITY.md."""

from __future__ import annotations

import signal

from bench import bus_load, sigkill


def test_foreign_flood_loses_no_own_frames_and_logs_everything(tmp_path):
    r = bus_load.phase("flood", 2.0, 4000.0, 0.3, tmp_path)
    assert r["flood_sent"] > 6000
    assert r["own_frames_lost"] == 0 and r["own_frames_received"] == r["mcu_frames_sent"] > 5000
    assert r["foreign_rejected"] == r["flood_sent"] and r["e2e_errors"] == 0
    assert r["frames_received"] == r["mcu_frames_sent"] + r["flood_sent"]
    # every own frame is logged; of the foreign ones the first 100 per second, the rest counted
    assert r["log_dropped"] == 0 and 0 < r["foreign_logged"] <= 100 * 4 and r["foreign_unlogged"] > 0
    assert r["frames_logged_mcap"] == r["frames_received"] - r["foreign_unlogged"]


def test_flood_from_other_processes_on_the_local_bus_loses_no_own_frames(tmp_path):
    # the MCU emulator and the flooder in their own processes (afo-local bus), the controller here
    r = bus_load.phase_processes("flood", 2.0, 4000.0, 0.3, tmp_path)
    assert r["mcu"]["error"] is None and r["mcu"]["tx_dropped"] == 0 and r["flood_tx_dropped"] == 0
    assert r["flood_sent"] > 6000 and r["mcu_frames_sent"] > 5000
    assert r["own_frames_lost"] == 0 and r["own_frames_received"] == r["mcu_frames_sent"]
    assert r["foreign_rejected"] == r["flood_sent"] and r["e2e_errors"] == 0
    assert r["log_dropped"] == 0 and r["frames_logged_mcap"] == r["frames_received"] - r["foreign_unlogged"]
    # the controller's ACT_COMMAND frames reached the other process (applied, or ignored while not active)
    assert r["mcu"]["commands_applied"] + r["mcu"]["commands_ignored"] > 500


def test_sigkilled_controller_leaves_a_complete_log_with_every_frame_handed_over(tmp_path):
    import random

    row = sigkill.one_run(0, random.Random(1), tmp_path, 1.5, 2.5)
    assert "error" not in row, row
    assert row["returncode"] == -signal.SIGKILL and row["writers_left"] == 0
    # the log writer process finished the file after the kill: summary + footer, nothing handed over lost
    assert row["complete"] and row["producer_closed"] is False
    assert row["chunks"] >= 1 and row["can_rx_logged"] > 100 and row["encoder_sample_gaps"] == 0
    assert row["handed_over_can_rx"] == row["can_rx_logged"] and row["lost_handed_over"] == 0
    assert row["lost_frames"] is not None and row["at_most_last_chunk_lost"]


def test_controller_and_writer_killed_together_leave_a_log_readable_to_its_last_chunk(tmp_path):
    import random

    # killed 1.5-2.5 s after the log appears: past the 1 s chunk age, so at least one chunk is complete
    row = sigkill.one_run(0, random.Random(2), tmp_path, 1.5, 2.5, kill="both")
    assert "error" not in row, row
    assert row["returncode"] == -signal.SIGKILL and row["writers_left"] == 0
    assert not row["complete"] and row["lost_handed_over"] is None   # the counter page died with the writer
    assert row["chunks"] >= 1 and row["can_rx_logged"] > 100
    assert row["encoder_sample_gaps"] == 0 and row["torn_tail_lt_one_chunk"]   # every written chunk reads
    assert row["lost_frames"] is not None


def _ev(**kw):
    ev = {"wall_ms": 2.0, "runnable_wait_ms": 0.0, "nvcsw": 1, "on_cpu_ms": 0.5, "majflt": 0, "minflt": 0,
          "steal_ticks": 0}
    ev.update(kw)
    return ev


def test_stall_probe_names_the_cause_of_a_stall():
    cause = bus_load.StallProbe.cause
    assert cause(_ev(wall_ms=1.9), 2.0).startswith("none")
    assert cause(_ev(wall_ms=6.0, runnable_wait_ms=3.5), 2.0) == "preempted"
    assert cause(_ev(wall_ms=5.0, nvcsw=16, on_cpu_ms=0.5), 2.0) == "blocked"   # the GIL: many waits, no CPU
    assert cause(_ev(wall_ms=5.0, minflt=400), 2.0) == "page faults"
    assert cause(_ev(wall_ms=5.0, on_cpu_ms=4.5), 2.0) == "own CPU"
    assert cause(_ev(wall_ms=7.0), 2.0).startswith("off CPU")                   # not run, not runnable, not blocked
    assert cause(_ev(wall_ms=103.0, on_cpu_ms=1.4, steal_ticks=10), 2.0) == "host steal"
    assert cause(_ev(wall_ms=6.0, steal_ticks=1), 2.0).startswith("off CPU")    # 10 ms ticks: too coarse below 10 ms


def test_stall_probe_records_a_long_period_with_its_sleep():
    import time

    probe = bus_load.StallProbe(None, stall_ms=3.0)
    probe.after_step(0)
    probe.after_step(0)        # back to back (a stall only if this process was preempted in between)
    time.sleep(0.02)           # at least one voluntary switch, almost no CPU
    probe.after_step(0)
    res = probe.result(period_ms=2.0)
    assert res["periods"] == 3 and 1 <= res["stalls"] == len(res["events"]) <= 2
    ev = res["events"][-1]
    assert ev["wall_ms"] >= 20.0 and ev["nvcsw"] >= 1 and ev["on_cpu_ms"] < ev["wall_ms"]
    # (which cause depends on the machine: a loaded one charges this thread up to ~2 ms of CPU around a
    # sleep and may preempt it; the rule itself is tested above)
    assert ev["cause"] == bus_load.StallProbe.cause(ev, 2.0) and res["causes_of_recorded_stalls"][ev["cause"]] >= 1
    assert any(t["loop"] for t in res["threads"])
    probe.close()
    probe.close()   # idempotent
