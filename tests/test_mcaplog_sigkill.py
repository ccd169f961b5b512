"""SIGKILL durability: a process logging at a high rate is killed; the file keeps every finished chunk."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from mcap.stream_reader import StreamReader

from device.logging import read_log

CHILD = textwrap.dedent(
    """
    import sys, time
    from device.logging import McapLogger
    lg = McapLogger(sys.argv[1], chunk_size=64 * 1024, queue_size=1_000_000)
    i = 0
    last = -1
    while True:
        for _ in range(20):
            lg.log("/can/rx", time.monotonic_ns(), {"id": 0x101, "data": "%016x" % i, "ok": True,
                                                   "error": None, "seq": i})
            i += 1
        d = lg.stats().durable
        if d != last:
            print("durable", d, flush=True)
            last = d
        time.sleep(0.001)  # ~20 k messages/s
    """
)


def test_sigkill_keeps_all_but_the_last_chunk(tmp_path: Path):
    path = tmp_path / "killed.mcap"
    root = Path(__file__).resolve().parent.parent
    env = {**os.environ, "PYTHONPATH": str(root)}
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True,
                            env=env, cwd=root)
    durable = 0
    try:
        deadline = time.monotonic() + 60
        assert proc.stdout is not None
        while durable < 6000 and time.monotonic() < deadline:  # at least a few 64 KiB chunks on disk
            line = proc.stdout.readline()
            if not line:
                break
            durable = max(durable, int(line.split()[1]))
        assert durable >= 6000, "the child never got several chunks to the file"
    finally:
        proc.send_signal(signal.SIGKILL)
        rest, _ = proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    for line in rest.splitlines():  # everything the child reported before it died
        durable = max(durable, int(line.split()[1]))

    r = read_log(path)
    seqs = [m["seq"] for t, _, m in r]
    assert r.truncated and not r.complete, r.report()
    assert seqs == list(range(len(seqs))), "messages must be a gap-free prefix"
    assert len(seqs) >= durable, f"read {len(seqs)}, but {durable} were reported durable before the kill"
    # at most the chunk in progress (plus what was still queued) is lost: one 64 KiB chunk holds < 1000
    # of these messages, and the child never queued far ahead at this rate
    assert r.chunks >= 3

    # mcap's own stream reader opens the file and reads the same complete chunks before the damage
    n = 0
    with open(path, "rb") as f:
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


def test_device_run_killed_with_sigkill_leaves_a_readable_log(tmp_path: Path):
    """`afo-device run` (scripted MCU, real loop and logger) SIGKILLed mid-run: the MCAP file reads
    back up to its last complete chunk, and what it holds is a gap-free prefix of the run."""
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
    r = read_log(logs[0])
    msgs = list(r)
    assert r.truncated and not r.complete, r.report()
    assert "afo_run" in r.metadata and "afo_log_stats" not in r.metadata  # opened, never closed
    topics = {t for t, _, _ in msgs}
    assert {"/can/rx", "/can/tx", "/sensors", "/observation", "/action", "/timing"} <= topics
    cycles = [m["cycle"] for t, _, m in msgs if t == "/timing"]
    assert len(cycles) > 100 and cycles == list(range(cycles[0], cycles[0] + len(cycles)))
    assert all(m["ok"] for t, _, m in msgs if t == "/can/rx")
    # more than 6 x 64 KiB were on disk at the kill: all of it but the chunk in progress reads back
    assert r.chunks >= 5
