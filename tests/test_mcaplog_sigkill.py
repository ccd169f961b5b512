"""SIGKILL durability: a process logging at a high rate is killed; its writer process finishes the file with
every record handed over; killing the writer too keeps every finished chunk."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from device.logging import read_log

CHILD = textwrap.dedent(
    """
    import sys, time
    from device.logging import McapLogger
    lg = McapLogger(sys.argv[1], chunk_size=64 * 1024, queue_size=1_000_000)
    print("writer", lg.writer_pid, flush=True)
    i = 0
    last = -1
    while True:
        for _ in range(20):
            lg.log("/can/rx", time.monotonic_ns(), {"id": 0x101, "data": "%016x" % i, "ok": True,
                                                   "error": None, "seq": i})
            i += 1
        d = lg.stats().durable
        if d != last:
            print("durable", d, i, flush=True)
            last = d
        time.sleep(0.001)  # ~20 k messages/s
    """
)


def _start_child(path: Path) -> tuple[subprocess.Popen, int]:
    root = Path(__file__).resolve().parent.parent
    env = {**os.environ, "PYTHONPATH": str(root)}
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True,
                            env=env, cwd=root)
    assert proc.stdout is not None
    first = proc.stdout.readline().split()
    assert first and first[0] == "writer", first
    return proc, int(first[1])


def _wait_durable(proc: subprocess.Popen, n: int) -> tuple[int, int]:
    durable = handed = 0
    deadline = time.monotonic() + 60
    while durable < n and time.monotonic() < deadline:  # at least a few 64 KiB chunks on disk
        line = proc.stdout.readline()
        if not line:
            break
        durable, handed = max(durable, int(line.split()[1])), max(handed, int(line.split()[2]))
    assert durable >= n, "the child never got several chunks to the file"
    return durable, handed


def _wait_gone(pid: int, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.02)
    raise AssertionError(f"writer process {pid} still running {timeout} s after its producer died")


def test_sigkill_of_the_producer_loses_nothing_it_handed_over(tmp_path: Path):
    """The logging process is SIGKILLed: its writer process reads what was handed over to the end and
    finishes the file (footer), so every message logged before the kill is in it, gap-free."""
    path = tmp_path / "killed.mcap"
    proc, writer = _start_child(path)
    try:
        durable, handed = _wait_durable(proc, 6000)
    finally:
        proc.send_signal(signal.SIGKILL)
        rest, _ = proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    for line in rest.splitlines():  # everything the child reported before it died
        handed = max(handed, int(line.split()[2]))
    _wait_gone(writer)

    r = read_log(path)
    seqs = [m["seq"] for t, _, m in r]
    assert r.complete and not r.truncated, r.report()            # summary and footer written after the kill
    assert seqs == list(range(len(seqs))), "messages must be a gap-free prefix"
    assert len(seqs) >= handed >= durable, f"read {len(seqs)}, but {handed} were handed over before the kill"
    stats = r.metadata["afo_log_stats"]
    assert json.loads(stats["producer_closed"]) is False         # ended by EOF, not by close()
    # what the producer had handed over when it died (its counter page) is exactly what the file holds
    assert json.loads(stats["handed_over_records"]) == len(seqs)
    assert json.loads(stats["handed_over_can_rx"]) == len(seqs)
    assert not list(tmp_path.glob(".*.reserve-*"))

    # mcap's own reader (seeking, with the summary section) reads the whole file
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == len(seqs)


def test_sigkill_of_producer_and_writer_keeps_all_finished_chunks(tmp_path: Path):
    """Both processes SIGKILLed at once: the file is torn, but reads back to its last complete chunk."""
    path = tmp_path / "both.mcap"
    proc, writer = _start_child(path)
    try:
        durable, _ = _wait_durable(proc, 6000)
    finally:
        os.kill(writer, signal.SIGKILL)       # (the writer runs in its own session)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=30)
    _wait_gone(writer)
    r = read_log(path)
    seqs = [m["seq"] for t, _, m in r]
    assert r.truncated and not r.complete, r.report()
    assert seqs == list(range(len(seqs))), "messages must be a gap-free prefix"
    assert len(seqs) >= durable and r.chunks >= 3
    n = 0
    with open(path, "rb") as f:  # mcap's stream reader reads the same complete chunks before the damage
        try:
            for rec in StreamReader(f, validate_crcs=True).records:
                n += type(rec).__name__ == "Message"
        except Exception:  # noqa: BLE001 - the torn tail
            pass
    assert n == len(seqs)


def test_normal_exit_without_close_finishes_the_file(tmp_path: Path):
    path = tmp_path / "exit.mcap"
    root = Path(__file__).resolve().parent.parent
    code = textwrap.dedent(
        """
        import sys
        from device.logging import open_run_logger
        lg = open_run_logger(sys.argv[1])
        for i in range(500):
            lg.log("/action", i + 1, {"sample_id": i, "raw": 0.5, "command": 0.25})
        """
    )
    subprocess.run([sys.executable, "-c", code, str(path)], check=True, cwd=root, timeout=60,
                   env={**os.environ, "PYTHONPATH": str(root)})
    r = read_log(path)
    assert [m["sample_id"] for _, _, m in r] == list(range(500))
    assert r.complete and int(r.metadata["afo_log_stats"]["chunks"]) >= 1


def test_device_run_killed_with_sigkill_leaves_a_complete_log(tmp_path: Path):
    """`afo-device run` (scripted MCU, real loop and logger) SIGKILLed mid-run: the writer process
    finishes the MCAP file, which holds every frame the loop handed over, gap-free."""
    import yaml

    root = Path(__file__).resolve().parent.parent
    data = yaml.safe_load((root / "device" / "default_config.yaml").read_text())
    data["policy"]["path"] = str(root / "device" / "policies" / "example_orthosis_untrained.onnx")
    data["policy"]["sha256"] = None
    data["logging"]["dir"] = str(tmp_path / "logs")
    data["bus"]["channel"] = f"sigkill-{os.getpid()}"
    cfg = tmp_path / "device.yaml"
    cfg.write_text(yaml.safe_dump(data))
    proc = subprocess.Popen(
        [sys.executable, "-m", "device", "run", "--config", str(cfg), "--scripted-mcu", "--duration", "60"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=root,
        env={**os.environ, "PYTHONPATH": str(root)},
    )
    try:
        deadline = time.monotonic() + 60
        logs: list[Path] = []
        while time.monotonic() < deadline and proc.poll() is None:
            logs = list((tmp_path / "logs").glob("*.mcap"))
            if logs and logs[0].stat().st_size > 6 * 64 * 1024:  # several finished 64 KiB chunks
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be killed"
        assert logs and logs[0].stat().st_size > 6 * 64 * 1024, "the run never wrote several chunks"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    deadline = time.monotonic() + 30
    r = read_log(logs[0])
    msgs = list(r)
    while not r.complete and time.monotonic() < deadline:  # the writer finishes the file after the kill
        time.sleep(0.1)
        r = read_log(logs[0])
        msgs = list(r)
    assert r.complete and not r.truncated, r.report()
    stats = r.metadata["afo_log_stats"]
    assert "afo_run" in r.metadata and json.loads(stats["producer_closed"]) is False
    topics = {t for t, _, _ in msgs}
    assert {"/can/rx", "/can/tx", "/sensors", "/observation", "/action", "/timing"} <= topics
    cycles = [m["cycle"] for t, _, m in msgs if t == "/timing"]
    assert len(cycles) > 100 and cycles == list(range(cycles[0], cycles[0] + len(cycles)))
    rx = [m for t, _, m in msgs if t == "/can/rx"]
    assert all(m["ok"] for m in rx)
    # every /can/rx frame the loop handed over before it died is in the file (none lost)
    assert json.loads(stats["handed_over_can_rx"]) == len(rx)
    assert r.chunks >= 5
