"""MCU emulator on a real python-can virtual bus, driven by a scripted PC that uses the device codec."""

import itertools

import can
import pytest

from device.protocol import load_contract
from hil_sim.faults import FaultInjector, parse_faults
from hil_sim.mcu import FLAG_HEARTBEAT_TIMEOUT, FLAG_RESET, McuConfig, McuEmulator, McuMode
from hil_sim.plant import ActuatorParams, PlaybackParams, ReferencePlaybackPlant

DB = load_contract()
_chan = itertools.count()


class Rig:
    """MCU + plant on one virtual channel, and the PC's end of the same channel."""

    def __init__(self, faults=(), **mcu_kw):
        ch = f"test-mcu-{next(_chan)}"
        self.sim_bus = can.Bus(interface="virtual", channel=ch)
        self.pc = can.Bus(interface="virtual", channel=ch)
        self.plant = ReferencePlaybackPlant(PlaybackParams(actuator=ActuatorParams(delay_s=0.0)))
        self.mcu = McuEmulator(self.sim_bus, self.plant, config=McuConfig(**mcu_kw),
                               faults=FaultInjector(parse_faults(list(faults))), contract=DB)
        self.k = 0
        self.counters = {}
        self.rx = []

    def send(self, name, signals, sample_id=0, counter=None, corrupt=False):
        c = self.counters.get(name, 0) if counter is None else counter
        self.counters[name] = (c + 1) % 16
        data = bytearray(DB.encode(name, signals, counter=c, sample_id=sample_id))
        if corrupt:
            data[0] ^= 0xFF
        self.pc.send(can.Message(arbitration_id=DB.frame_id(name), data=data, is_extended_id=False))

    def tick(self, n=1, heartbeat=True, enable=True, command=None):
        for _ in range(n):
            if self.k % 10 == 0:
                if heartbeat:
                    self.send("PC_HEARTBEAT", {"PcState": 2, "UptimeMs": self.k})
                self.send("PC_CONTROL", {"Enable": int(enable), "EStop": 0, "ResetFault": 0})
            if command is not None:
                self.send("ACT_COMMAND", {"Command": command, "Valve": 1}, sample_id=self.k % 4096)
            t = self.k * 0.001
            if self.k:
                self.plant.step(2)
            self.mcu.tick(t)
            self.k += 1
            while (m := self.pc.recv(0)) is not None:
                self.rx.append(DB.decode(m.arbitration_id, bytes(m.data)))

    def statuses(self):
        return [d for d in self.rx if d.name == "MCU_STATUS"]

    def close(self):
        self.sim_bus.shutdown()
        self.pc.shutdown()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def test_sensor_frames_share_sample_ids_at_the_mcu_rate(rig):
    rig.tick(100)
    sensors = [d for d in rig.rx if d.name != "MCU_STATUS"]
    by_sample = {}
    for d in sensors:
        by_sample.setdefault(d.sample_id, set()).add(d.name)
    # boot (20 ms) sends no sensor frames; afterwards every tick carries all five frames
    assert len(by_sample) == 80
    assert all(v == {"ENCODER", "LOADCELL", "FT_CUFF", "FSR_RIGHT", "FSR_LEFT"} for v in by_sample.values())
    assert sorted(by_sample) == list(range(80))
    enc = [d.counter for d in sensors if d.name == "ENCODER"]
    assert all((b - a) % 16 == 1 for a, b in zip(enc, enc[1:]))
    assert len(rig.statuses()) == 10                       # 100 Hz
    assert rig.mcu.stats.frames_sent == len(rig.rx)


def test_commands_drive_the_actuator_only_when_enabled(rig):
    rig.tick(30, enable=False, command=0.8)
    assert rig.mcu.mode is McuMode.READY and rig.plant.truth().cable_force == 0.0
    assert rig.mcu.stats.commands_ignored == 30
    rig.tick(100, command=0.8)
    assert rig.mcu.mode is McuMode.ACTIVE
    assert rig.plant.truth().cable_force > 0.5 * 600 * 0.8
    assert rig.statuses()[-1].signals["McuState"] == McuMode.ACTIVE


def test_bad_command_frames_are_ignored_and_counted(rig):
    rig.tick(40)
    rig.send("ACT_COMMAND", {"Command": 1.0, "Valve": 1}, corrupt=True)
    rig.tick(1)
    assert rig.mcu.stats.rx_bad == 1 and rig.mcu.command == 0.0
    rig.send("ACT_COMMAND", {"Command": 0.3, "Valve": 1}, counter=5)
    rig.send("ACT_COMMAND", {"Command": 0.9, "Valve": 1}, counter=5)   # repeated counter: stale frame
    rig.tick(1)
    assert rig.mcu.stats.rx_repeated == 1 and rig.mcu.command == pytest.approx(0.3, abs=1e-4)


def test_watchdog_vents_when_heartbeats_stop(rig):
    rig.tick(100, command=0.8)
    assert rig.plant.truth().cable_force > 100
    rig.tick(80, heartbeat=False, command=0.8)
    assert rig.mcu.mode is McuMode.VENTED
    assert rig.plant.truth().cable_force == 0.0
    assert rig.mcu.stats.watchdog_trips == 1
    st = rig.statuses()[-1].signals
    assert st["McuState"] == McuMode.VENTED and int(st["FaultFlags"]) & FLAG_HEARTBEAT_TIMEOUT
    # latched: heartbeats alone do not re-arm; an Enable 0 -> 1 edge does
    rig.tick(20, command=0.8)
    assert rig.mcu.mode is McuMode.VENTED
    rig.tick(20, enable=False)
    rig.tick(20, command=0.8)
    assert rig.mcu.mode is McuMode.ACTIVE


def test_watchdog_trip_time():
    r = Rig()
    try:
        r.tick(100, command=0.5)
        last_hb = (r.k - 1) // 10 * 10 * 0.001
        for _ in range(100):
            r.tick(1, heartbeat=False, command=0.5)
            if r.mcu.mode is McuMode.VENTED:
                break
        t_trip = (r.k - 1) * 0.001
        assert 0.05 < t_trip - last_hb <= 0.052
    finally:
        r.close()


def test_estop_latches_fault_until_reset(rig):
    rig.tick(40, command=0.5)
    rig.send("PC_CONTROL", {"Enable": 1, "EStop": 1, "ResetFault": 0})
    rig.tick(1)
    assert rig.mcu.mode is McuMode.FAULT and rig.plant.truth().cable_force == 0.0
    rig.tick(30, command=0.5)
    assert rig.mcu.mode is McuMode.FAULT
    rig.send("PC_CONTROL", {"Enable": 1, "EStop": 0, "ResetFault": 1})
    rig.tick(1)
    assert rig.mcu.mode is McuMode.ACTIVE


def test_mcu_reset_fault_restarts_counters_and_reports_boot():
    r = Rig(faults=[{"kind": "mcu_reset", "at": 0.05, "boot_s": 0.03}])
    try:
        r.tick(120, command=0.5)
        st = r.statuses()
        states = [int(s.signals["McuState"]) for s in st]
        assert McuMode.BOOT in states[3:]                         # boot again after the reset
        assert int(st[-1].signals["ResetCount"]) == 1 and int(st[-1].signals["FaultFlags"]) & FLAG_RESET
        enc = [d for d in r.rx if d.name == "ENCODER"]
        sids = [d.sample_id for d in enc]
        assert sids.index(0, 1) > 0                               # sample ids restart from 0
        assert r.mcu.faults.records[0].mcu_vented_t == pytest.approx(0.05)
    finally:
        r.close()


def test_bus_off_sends_nothing_and_loses_heartbeats():
    r = Rig(faults=[{"kind": "bus_off", "at": 0.05, "duration_s": 0.1}])
    try:
        r.tick(50, command=0.5)
        n = len(r.rx)
        r.tick(100, command=0.5)
        assert len(r.rx) == n                                     # silent while bus-off
        assert r.mcu.mode is McuMode.VENTED                       # it heard no heartbeat either
        r.tick(20, command=0.5)
        assert len(r.rx) > n
    finally:
        r.close()


def test_unassisted_mode_never_drives():
    r = Rig(assist=False)
    try:
        r.tick(150, command=1.0)
        assert r.mcu.mode is McuMode.ACTIVE and r.plant.truth().cable_force == 0.0
    finally:
        r.close()


def test_pc_frames_can_be_faulted_at_the_mcu_receiver():
    """Dropping ACT_COMMAND at the MCU's receiver trips the command-timeout vent."""
    from hil_sim.mcu import FLAG_COMMAND_TIMEOUT

    r = Rig(faults=[{"kind": "drop", "at": 0.1, "duration_s": 0.3, "frames": ["ACT_COMMAND"]}])
    try:
        r.tick(100, command=0.5)
        assert r.mcu.mode is McuMode.ACTIVE
        r.tick(150, command=0.5)
        assert r.mcu.mode is McuMode.VENTED
        assert int(r.statuses()[-1].signals["FaultFlags"]) & FLAG_COMMAND_TIMEOUT
        assert r.plant.truth().cable_force == 0.0
        assert r.mcu.faults.records[0].mcu_vented_t == pytest.approx(0.201, abs=0.002)
    finally:
        r.close()
