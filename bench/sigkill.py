"""Log durability under SIGKILL (issue 9): `python -m bench.sigkill [--runs 24] [--seed 0] [--kill controller|both]`.

Each run starts the real controller as its own process (`python -m device run`, the shipped config
with only the bus and the log directory changed; the policy path made absolute) on a loopback python-can-remote bus
whose MCU (`device.scripted_mcu.ScriptedMcu`, 500 Hz) runs in this process, waits until its MCAP log
exists, starts the MCU, and SIGKILLs the controller at a random moment (uniform in `--min-s`..`--max-s`
after that). `--mcu inprocess` runs the MCU inside the controller (`--scripted-mcu`) instead. Then:

- `--kill controller` (default) SIGKILLs the controller only: its MCAP writer process (`device.logging`)
  then reads what was handed over to EOF and finishes the file; the bench waits for that (footer, or
  the writer gone). `--kill both` SIGKILLs the writer and the controller back to back (the harsh
  case: a torn file);
- the file is opened with the mcap library (`mcap.stream_reader.StreamReader`, CRCs checked) and with
  the device's reader; every complete chunk must read; what follows the last complete record (the torn
  tail) must be smaller than one chunk plus its index records (at most the last chunk is lost);
- handed over vs in the file (`lost_handed_over`): the controller's count of /can/rx frames handed to
  the logger (its shared counter page, which the writer copies into ``afo_log_stats`` at EOF) minus the
  /can/rx frames in the file: the frames the logging itself lost (`--kill controller` only: with
  `--kill both` the counter page dies with the writer);
- the readable part must be gap-free: the ENCODER frames logged on /can/rx carry consecutive sample ids
  (mod 4096) from the first to the last;
- lost frames are counted: with the MCU in this process, exactly: frames the MCU had sent before the
  kill minus /can/rx frames in the readable log (frames still in transit on the loopback count as lost);
  with `--mcu inprocess`, estimated from the frame rate in the log and the time from the last logged
  frame to the kill (both CLOCK_MONOTONIC). `lost_chunks` = lost frames / logged frames per chunk. These
  end-to-end figures also count frames still on the bus or in the controller's current period.

Last line: one JSON object with per-run rows and totals.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
CHUNK_SIZE = 64 * 1024
ENCODER_ID = 0x101


def _config(run_dir: Path, bus: dict | None = None, fifo: int = 0) -> Path:
    doc = yaml.safe_load((ROOT / "device" / "default_config.yaml").read_text())
    if bus is not None:
        doc["bus"] = bus
    if fifo > 0:  # the killed controller's loop under SCHED_FIFO (its log writer one below)
        doc["realtime"]["sched_fifo_priority"] = fifo
    pol = Path(doc["policy"]["path"])                   # the shipped policy (and its pinned sha256)
    doc["policy"]["path"] = str(pol if pol.is_absolute() else (ROOT / "device" / pol).resolve())
    doc["logging"]["dir"] = str(run_dir)
    p = run_dir / "config.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def analyse(path: Path, t_kill_ns: int, mcu_sent: int | None = None) -> dict:
    from mcap.records import Channel, Chunk, Footer
    from mcap.stream_reader import StreamReader, breakup_chunk

    from device.logging import read_log

    size = path.stat().st_size
    good_end = 0
    chunks = 0
    footer = False
    mcap_error = None
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True, emit_chunks=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Chunk):
                    breakup_chunk(rec, validate_crc=True)
                    chunks += 1
                elif isinstance(rec, Footer):
                    footer = True
                elif isinstance(rec, Channel):
                    pass
                good_end = f.tell()
        except Exception as e:  # noqa: BLE001 - the torn tail
            mcap_error = f"{type(e).__name__}: {e}"
    if footer:
        good_end = size   # (only the closing magic follows the footer record)
    r = read_log(path)
    rx_t, enc_sids = [], []
    topics: dict[str, int] = {}
    for topic, t, msg in r:
        topics[topic] = topics.get(topic, 0) + 1
        if topic == "/can/rx":
            rx_t.append(t)
            if msg.get("id") == ENCODER_ID and msg.get("ok"):
                d = bytes.fromhex(msg["data"])
                enc_sids.append((d[1] >> 4) | (d[2] << 4))
    gaps = sum(1 for a, b in zip(enc_sids, enc_sids[1:]) if (b - a) % 4096 != 1)
    rate = None
    lost_s = lost = None
    if len(rx_t) > 100:
        rate = (len(rx_t) - 1) / ((rx_t[-1] - rx_t[0]) * 1e-9)
        lost_s = max(0.0, (t_kill_ns - rx_t[-1]) * 1e-9)
        lost = round(rate * lost_s) if mcu_sent is None else mcu_sent - len(rx_t)
    per_chunk = len(rx_t) / chunks if chunks else None
    lost_chunks = None if (lost is None or not per_chunk) else lost / per_chunk
    st = r.metadata.get("afo_log_stats") or {}
    handed = json.loads(st["handed_over_can_rx"]) if "handed_over_can_rx" in st else None
    return {
        "complete": r.complete, "producer_closed": json.loads(st["producer_closed"]) if "producer_closed" in st else None,
        "handed_over_can_rx": handed, "lost_handed_over": None if handed is None else handed - len(rx_t),
        "bytes": size, "readable_bytes": good_end, "torn_tail_bytes": size - good_end,
        "chunks": chunks, "footer": footer, "mcap_error": mcap_error,
        "messages": r.messages, "reader_chunks": r.chunks, "truncated": r.truncated,
        "can_rx_logged": len(rx_t), "encoder_sample_gaps": gaps,
        "rx_rate_hz": rate, "lost_s": lost_s, "lost_frames": lost, "lost_frames_exact": mcu_sent is not None,
        "rx_frames_per_chunk": per_chunk, "lost_chunks": lost_chunks, "mcu_sent": mcu_sent, "topics": topics,
        "torn_tail_lt_one_chunk": (size - good_end) < CHUNK_SIZE,
        "at_most_last_chunk_lost": (size - good_end) < CHUNK_SIZE and lost_chunks is not None and lost_chunks <= 1.0,
    }


def one_run(i: int, rng: random.Random, base: Path, min_s: float, max_s: float, mcu_mode: str = "remote",
            fifo: int = 0, kill: str = "controller") -> dict:
    run_dir = base / f"run{i:02d}"
    run_dir.mkdir(parents=True)
    server = mcu = mcu_bus = None
    if mcu_mode == "remote":
        import can

        from device.scripted_mcu import ScriptedMcu
        from hil_sim.transport import RemoteCanServer

        server = RemoteCanServer(channel=f"sigkill{i}").start()
        mcu_bus = can.Bus(interface="remote", channel=server.url)
        mcu = ScriptedMcu(mcu_bus, rate_hz=500.0)
        cfg = _config(run_dir, {"interface": "remote", "channel": server.url, "bitrate": None, "kwargs": {}}, fifo)
        extra = []
    else:
        cfg = _config(run_dir, fifo=fifo)
        extra = ["--scripted-mcu"]
    try:
        return _run_and_kill(i, rng, run_dir, cfg, extra, mcu, min_s, max_s, kill)
    finally:
        if mcu is not None:
            mcu.stop()
        if mcu_bus is not None:
            mcu_bus.shutdown()
        if server is not None:
            server.stop()


def _children(pid: int) -> list[int]:
    """Child process ids of `pid` (Linux /proc), e.g. the controller's MCAP writer."""
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    """Whether `pid` still runs (a zombie waiting for its reaper does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def _run_and_kill(i, rng, run_dir, cfg, extra, mcu, min_s, max_s, kill="controller") -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "device", "run", "--config", str(cfg), *extra,
                             "--duration", "120"], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 60
    log = None
    while time.monotonic() < deadline and proc.poll() is None:
        logs = list(run_dir.glob("*.mcap"))
        if logs:
            log = logs[0]
            break
        time.sleep(0.02)
    if log is None:
        proc.kill()
        err = proc.communicate(timeout=30)[1].decode(errors="replace")
        return {"run": i, "error": f"no log appeared (rc {proc.returncode}): {err[-500:]}"}
    if mcu is not None:
        mcu.start()
    delay = rng.uniform(min_s, max_s)
    time.sleep(delay)
    writers = _children(proc.pid)
    sent = mcu.frames_sent if mcu is not None else None
    t_kill = time.monotonic_ns()
    if kill == "both":   # the log writer (its own session) and the controller, back to back
        for pid in writers:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    t_dead = time.monotonic()
    while any(_alive(w) for w in writers) and time.monotonic() - t_dead < 60:
        time.sleep(0.01)   # the writer finishes the file after its producer died
    row = {"run": i, "kill": kill, "kill_after_s": round(delay, 3), "returncode": proc.returncode,
           "writer_pids": writers, "writer_finish_s": round(time.monotonic() - t_dead, 3),
           "writers_left": sum(_alive(w) for w in writers)}
    row.update(analyse(log, t_kill, sent))
    row["stale_reserves"] = len(list(run_dir.glob(".*.reserve-*")))
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.sigkill", description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=24)
    ap.add_argument("--sched-fifo", type=int, default=0,
                    help="realtime.sched_fifo_priority of the killed controller (0: the shipped config)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--min-s", type=float, default=0.5, help="earliest kill after the log appears (s)")
    ap.add_argument("--max-s", type=float, default=4.0, help="latest kill after the log appears (s)")
    ap.add_argument("--keep", default=None, help="keep the logs under this directory")
    ap.add_argument("--kill", choices=("controller", "both"), default="controller",
                    help="SIGKILL the controller only (its log writer finishes the file) or with its writer")
    ap.add_argument("--mcu", choices=("remote", "inprocess"), default="remote",
                    help="MCU in this process over python-can-remote (exact lost count) or inside the controller")
    a = ap.parse_args(argv)
    rng = random.Random(a.seed)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as td:
        base = Path(a.keep) if a.keep else Path(td)
        rows = []
        for i in range(a.runs):
            row = one_run(i, rng, base, a.min_s, a.max_s, a.mcu, a.sched_fifo, a.kill)
            rows.append(row)
            if "error" in row:
                print(f"sigkill: run {i}: {row['error']}", file=sys.stderr, flush=True)
                continue
            print(f"sigkill: run {i:2d}: killed after {row['kill_after_s']:.2f} s, {row['messages']} messages in "
                  f"{row['chunks']} chunks, torn tail {row['torn_tail_bytes']} B, lost {row['lost_frames']} frames "
                  f"({row['lost_chunks'] or 0:.2f} chunks, {(row['lost_s'] or 0) * 1e3:.0f} ms since the last logged), "
                  f"handed over - logged {row['lost_handed_over']}, complete {row['complete']}, "
                  f"gaps {row['encoder_sample_gaps']}", file=sys.stderr,
                  flush=True)
    ok = [r for r in rows if "error" not in r]
    lost = [r["lost_frames"] for r in ok if r["lost_frames"] is not None]
    chunks_lost = [r["lost_chunks"] for r in ok if r["lost_chunks"] is not None]
    handed = [r["lost_handed_over"] for r in ok if r["lost_handed_over"] is not None]
    res = {
        "bench": "sigkill", "kill": a.kill, "sched_fifo": a.sched_fifo, "runs": a.runs,
        "all_complete": all(r["complete"] for r in ok) and len(ok) == a.runs,
        "runs_with_handed_over_count": len(handed),
        "lost_handed_over_total": sum(handed) if handed else None,
        "lost_handed_over_max": max(handed) if handed else None,
        "writers_left": sum(r["writers_left"] for r in ok),
        "writer_finish_s_max": max((r["writer_finish_s"] for r in ok), default=None),
        "loadavg_1m_at_end": os.getloadavg()[0], "completed": len(ok), "errors": len(rows) - len(ok),
        "killed_by_sigkill": sum(r["returncode"] == -signal.SIGKILL for r in ok),
        "all_open_with_mcap": all(r["chunks"] > 0 and r["messages"] > 0 for r in ok) and len(ok) == a.runs,
        "all_at_most_last_chunk_lost": all(r["at_most_last_chunk_lost"] for r in ok) and len(ok) == a.runs,
        "all_gap_free": all(r["encoder_sample_gaps"] == 0 for r in ok),
        "lost_frames_total": sum(lost), "lost_frames_median": statistics.median(lost) if lost else None,
        "lost_frames_max": max(lost) if lost else None,
        "lost_ms_max": max((r["lost_s"] or 0) * 1e3 for r in ok) if ok else None,
        # (a run killed before its first chunk has no lost-chunk figure: it is not counted as open above)
        "lost_chunks_median": statistics.median(chunks_lost) if chunks_lost else None,
        "lost_chunks_max": max(chunks_lost) if chunks_lost else None,
        "runs_losing_at_most_last_chunk": sum(r["at_most_last_chunk_lost"] for r in ok),
        "all_torn_tails_lt_one_chunk": all(r["torn_tail_lt_one_chunk"] for r in ok),
        "mcu": a.mcu,
        "torn_tail_bytes_max": max(r["torn_tail_bytes"] for r in ok) if ok else None,
        "stale_reserves_left": sum(r["stale_reserves"] for r in ok),
        "wall_s": time.perf_counter() - t0,
        "rows": rows,
    }
    print(json.dumps(res))
    ok_all = res["all_open_with_mcap"] and res["all_torn_tails_lt_one_chunk"] and res["all_gap_free"]
    if a.kill == "controller":   # the writer finished every file with every frame handed over
        ok_all = ok_all and res["all_complete"] and res["lost_handed_over_max"] == 0
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
