"""python-can-remote between two processes on 127.0.0.1: `afo-hil serve --bus remote` in a child
process plays the MCU; this process runs the real device controller over `interface: remote`."""

import dataclasses
import json
import subprocess
import sys
import threading

import can
import pytest

from hil_sim.transport import RemoteCanServer, TransportConfig, TransportError, check_loopback


def test_remote_refuses_non_loopback_hosts():
    for host in ("0.0.0.0", "192.168.1.2", "example.org"):
        with pytest.raises(TransportError, match="loopback"):
            check_loopback(host)
    with pytest.raises(TransportError, match="loopback"):
        TransportConfig(kind="remote", host="0.0.0.0")
    with pytest.raises(TransportError, match="loopback"):
        RemoteCanServer(host="0.0.0.0")


def test_server_relays_frames_between_two_clients():
    with RemoteCanServer(channel="relay") as server:
        a = can.Bus(interface="remote", channel=server.url)
        b = can.Bus(interface="remote", channel=server.url)
        try:
            a.send(can.Message(arbitration_id=0x101, data=bytes(range(8)), is_extended_id=False))
            msg = b.recv(5.0)
            assert msg is not None and msg.arbitration_id == 0x101 and bytes(msg.data) == bytes(range(8))
        finally:
            a.shutdown()
            b.shutdown()
    assert server.proc is None


def test_device_controller_against_simulator_in_another_process():
    from hil_sim.demo import _peek_device_config, load_device_config, resolve_policy

    proc = subprocess.Popen([sys.executable, "-m", "hil_sim.cli", "serve", "--bus", "remote", "--duration", "4.5",
                             "--plant", "playback"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = json.loads(proc.stdout.readline())
        bus_cfg = first["device_bus"]
        assert bus_cfg["interface"] == "remote" and bus_cfg["channel"].startswith("ws://127.0.0.1:")
        from device.loop import build_controller
        from device.safety import State

        cfg = _peek_device_config()
        policy_path = resolve_policy(None, cfg)[0]
        cfg = load_device_config(bus_cfg, policy_path, cfg.logging.dir)
        # the loopback path adds websocket latency on a shared machine: allow it in the stale check
        cfg = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, stale_timeout_s=0.1))
        from hil_sim.demo import RulePolicy

        ctl = build_controller(cfg, policy=RulePolicy() if policy_path is None else None)
        states = []
        th = threading.Thread(target=lambda: states.append(ctl.run(duration_s=2.0, realtime=False)))
        th.start()
        th.join(30)
        ctl.bus.shutdown()
        summary = states[0]
        assert summary.frames_received > 1000, summary
        assert summary.samples > 200
        assert any(t.to_state is State.RUNNING for t in ctl.safety.transitions), ctl.safety.transitions
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    final = json.loads(out.strip().splitlines()[-1])
    assert final["mcu"]["frames_received"] > 200          # the device's commands crossed over
    # the commands drove the actuator (how many MCU ticks did depends on the shipped policy's valve
    # decisions: the trained default opens it for a few tens of ms in these 2 s, the untrained one for 100s)
    assert final["mcu"]["commands_applied"] > 0, final
    assert final["mcu"]["rx_bad"] == 0
