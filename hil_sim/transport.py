"""CAN transports for the HIL: in-process `virtual`, loopback `remote` between processes, or real hardware.

- `virtual`: python-can's in-process virtual bus (channel name = bus name); simulator and controller
  in one process.
- `remote`: a `can_remote` server (python-can-remote) serving a virtual channel, bound to 127.0.0.1
  only, started and stopped by `RemoteCanServer`. Both sides connect with `interface: remote`,
  `channel: ws://127.0.0.1:PORT/`.
- `local`: `device.localbus` (``interface: afo-local``), unix-domain sockets between processes of this
  machine, no server process and nothing on the network; `channel` names the bus. For load and
  real-time tests with the MCU emulator and other nodes in their own processes.
- `real`: any python-can interface (socketcan `can0`, `pcan`, `slcan`, ...), so the simulator can sit
  on a second PC as real HIL.
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

TRANSPORTS = ("virtual", "remote", "local", "real")


class TransportError(RuntimeError):
    """A bus could not be opened or the loopback server did not come up; the message says why."""


@dataclass(frozen=True)
class TransportConfig:
    """Where the simulator's bus lives. `interface`/`bitrate`/`kwargs` matter for `real` only."""

    kind: str = "virtual"
    channel: str = "afo"
    host: str = "127.0.0.1"
    port: int = 0                      # remote: 0 = pick a free loopback port
    interface: str = "socketcan"       # real
    bitrate: int | None = None         # real
    kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in TRANSPORTS:
            raise TransportError(f"transport kind {self.kind!r} unknown; use one of {TRANSPORTS}")
        if self.kind == "remote":
            check_loopback(self.host)
        if not 0 <= self.port <= 65535:
            raise TransportError(f"port {self.port} out of range 0..65535")

    @staticmethod
    def from_dict(d: dict | None) -> TransportConfig:
        d = dict(d or {})
        known = {"kind", "channel", "host", "port", "interface", "bitrate", "kwargs"}
        unknown = set(d) - known
        if unknown:
            raise TransportError(f"bus: unknown key(s) {sorted(unknown)}; known: {sorted(known)}")
        return TransportConfig(**d)


def check_loopback(host: str) -> None:
    """Refuse anything but a loopback address: the HIL server must never listen beyond this machine."""
    try:
        ok = ipaddress.ip_address(host).is_loopback
    except ValueError:
        ok = host == "localhost"
    if not ok:
        raise TransportError(f"remote CAN host {host!r} is not loopback; bind to 127.0.0.1 "
                             "(the HIL server must not listen on the network)")


def free_loopback_port() -> int:
    """An unused TCP port on 127.0.0.1 (released before returning; tiny race accepted)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def remote_url(host: str, port: int) -> str:
    return f"ws://{host}:{port}/"


def open_bus(cfg: TransportConfig, url: str | None = None) -> can.BusABC:
    """Open the simulator's side of the bus described by `cfg` (`url` for remote, from the server)."""
    try:
        if cfg.kind == "virtual":
            return can.Bus(interface="virtual", channel=cfg.channel, receive_own_messages=False)
        if cfg.kind == "remote":
            if cfg.port == 0 and url is None:
                raise TransportError("remote bus needs a port (or a running RemoteCanServer's url)")
            return can.Bus(interface="remote", channel=url or remote_url(cfg.host, cfg.port))
        if cfg.kind == "local":
            from device.localbus import LocalCanBus

            return LocalCanBus(cfg.channel, **cfg.kwargs)
        kwargs = dict(cfg.kwargs)
        if cfg.bitrate is not None:
            kwargs["bitrate"] = cfg.bitrate
        return can.Bus(interface=cfg.interface, channel=cfg.channel, **kwargs)
    except TransportError:
        raise
    except Exception as exc:   # python-can raises many types (CanError, OSError, ImportError, ...)
        raise TransportError(f"cannot open {cfg.kind} CAN bus {cfg.channel!r}: {exc}; check the interface "
                             "name, channel and that the driver / server is available") from exc


def device_bus_dict(cfg: TransportConfig, url: str | None = None) -> dict[str, Any]:
    """The `bus:` section for the device config that puts the controller on the same bus."""
    if cfg.kind == "virtual":
        return {"interface": "virtual", "channel": cfg.channel}
    if cfg.kind == "remote":
        return {"interface": "remote", "channel": url or remote_url(cfg.host, cfg.port)}
    if cfg.kind == "local":
        return {"interface": "afo-local", "channel": cfg.channel}
    out: dict[str, Any] = {"interface": cfg.interface, "channel": cfg.channel}
    if cfg.bitrate is not None:
        out["bitrate"] = cfg.bitrate
    if cfg.kwargs:
        out["kwargs"] = dict(cfg.kwargs)
    return out


class RemoteCanServer:
    """`python -m can_remote` serving a virtual channel on 127.0.0.1, as a managed subprocess.

    Use as a context manager; `url` is what clients pass as `channel` with `interface: remote`.
    The server's log goes to `log_path` (default: discarded).
    """

    def __init__(self, channel: str = "afo", host: str = "127.0.0.1", port: int = 0,
                 log_path: str | Path | None = None, start_timeout_s: float = 15.0):
        check_loopback(host)
        self.channel = channel
        self.host = host
        self.port = port or free_loopback_port()
        self.log_path = Path(log_path) if log_path else None
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return remote_url(self.host, self.port)

    def start(self) -> RemoteCanServer:
        if self.proc is not None:
            return self
        cmd = [sys.executable, "-m", "can_remote", "--interface", "virtual", "--channel", self.channel,
               "-H", self.host, "-p", str(self.port)]
        log = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL   # noqa: SIM115
        try:
            self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
        finally:
            if log is not subprocess.DEVNULL:
                log.close()
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise TransportError(f"can_remote server exited with code {self.proc.returncode}; is "
                                     "python-can-remote installed (pip install python-can-remote)?")
            with contextlib.suppress(OSError), socket.create_connection((self.host, self.port), timeout=0.2):
                return self
            time.sleep(0.05)
        self.stop()
        raise TransportError(f"can_remote server did not listen on {self.host}:{self.port} within "
                             f"{self.start_timeout_s:g} s; the machine may be overloaded, try again")

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        self.proc = None

    def __enter__(self) -> RemoteCanServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
