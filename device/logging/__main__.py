"""Inspect a device log: ``python -m device.logging RUN.mcap [--topic T] [--print N]``.

Prints what `read_log` recovered (messages per topic, chunks, complete or truncated and why) and the
logger's own stats record. Exit status: 0 complete, 2 truncated (the readable part was still shown),
1 unreadable.
"""

from __future__ import annotations

import argparse
import json
import sys

from device.logging.reader import read_log


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m device.logging", description=__doc__.splitlines()[0])
    ap.add_argument("path", help="MCAP file written by device.logging")
    ap.add_argument("--topic", action="append", help="only this topic (repeatable)")
    ap.add_argument("--print", type=int, default=0, metavar="N", help="print the first N messages as JSON")
    args = ap.parse_args(argv)
    try:
        r = read_log(args.path, topics=args.topic)
        shown = 0
        for topic, t_ns, msg in r:
            if shown < args.print:
                print(json.dumps({"topic": topic, "t_ns": t_ns, "message": msg}))
                shown += 1
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(r.report())
    for topic in sorted(r.per_topic):
        print(f"  {topic:16s} {r.per_topic[topic]:9d}")
    stats = r.metadata.get("afo_log_stats")
    if stats:
        dropped = sum(json.loads(stats.get("dropped", "{}")).values())
        errors = sum(json.loads(stats.get("errors", "{}")).values())
        print(f"  logger: {dropped} dropped, {errors} unencodable, writer failure: "
              f"{json.loads(stats.get('writer_failed', 'null'))}")
    return 0 if r.complete else 2


if __name__ == "__main__":
    sys.exit(main())
