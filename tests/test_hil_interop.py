"""Interop: traffic recorded with python-can's own logger (.asc and .blf), decoded with cantools from
the DBC, gives exactly the signal values the simulator sent."""

import itertools

import can
import cantools
import pytest

from device.protocol import DEFAULT_DBC, frame_crc, load_contract
from hil_sim.mcu import McuEmulator
from hil_sim.plant import ReferencePlaybackPlant
from hil_sim.sensor_models import SensorModels, SensorSuite

_chan = itertools.count()


class RecordingSuite(SensorSuite):
    """The simulator's real sensor suite, remembering the codes of every sample it produced."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.samples = []

    def sample(self, truth):
        raw = super().sample(truth)
        self.samples.append(raw)
        return raw


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_logged_traffic_decodes_with_cantools_to_the_sent_values(tmp_path, suffix):
    ch = f"interop-{next(_chan)}"
    sim_bus = can.Bus(interface="virtual", channel=ch)
    listen = can.Bus(interface="virtual", channel=ch)
    path = tmp_path / f"trace{suffix}"
    logger = can.Logger(str(path))          # python-can's writer for the suffix (ASCWriter / BLFWriter)
    plant = ReferencePlaybackPlant()
    suite = RecordingSuite(SensorModels.from_dict({"encoder": {"noise_counts": 2.0}, "ft": {"noise_n": 3.0}}), seed=4)
    mcu = McuEmulator(sim_bus, plant, sensors=suite, contract=load_contract())
    try:
        for k in range(80):
            if k:
                plant.step(2)
            mcu.tick(k * 0.001)
            while (msg := listen.recv(0)) is not None:
                logger(msg)                  # Listener.__call__ = on_message_received
    finally:
        logger.stop()
        listen.shutdown()
        sim_bus.shutdown()

    dbc = cantools.database.load_file(str(DEFAULT_DBC))
    frames = list(can.LogReader(str(path)))
    assert len(frames) == mcu.stats.frames_sent
    # sample k of the suite was sent with SampleId = k - (boot samples skipped: none are recorded)
    by_sid = {i: raw for i, raw in enumerate(suite.samples)}
    checked = 0
    for msg in frames:
        data = bytes(msg.data)
        assert frame_crc(msg.arbitration_id, data) == data[0]
        m = dbc.get_message_by_frame_id(msg.arbitration_id)
        values = m.decode(data, scaling=True, decode_choices=False)
        if m.name == "MCU_STATUS":
            continue
        sent = by_sid[int(values["SampleId"])].frames[m.name]
        for sig, code in sent.items():
            factor = m.get_signal_by_name(sig).scale
            assert values[sig] == pytest.approx(code * factor, rel=1e-12, abs=1e-12), (m.name, sig)
            checked += 1
    assert checked == 9 * len(suite.samples)     # 9 sensor signals per sample, every one compared
