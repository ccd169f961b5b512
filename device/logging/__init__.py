"""MCAP run log written off the control thread, and a reader that tolerates truncated files.

    log = open_run_logger("out/run.mcap")
    log.log("/timing", time.monotonic_ns(), {"cycle": 1, "period_error_us": 3.0, "compute_us": 20.0,
                                               "overrun": False})
    log.close()
    for topic, t_ns, msg in read_log("out/run.mcap"): ...
"""

from device.logging.reader import LogReader, read_log
from device.logging.schemas import STANDARD_TOPICS, generic_schema
from device.logging.writer import LogError, LogStats, McapLogger, UnknownTopic, open_run_logger

__all__ = [
    "LogError", "LogReader", "LogStats", "McapLogger", "STANDARD_TOPICS", "UnknownTopic", "generic_schema",
    "open_run_logger", "read_log",
]
