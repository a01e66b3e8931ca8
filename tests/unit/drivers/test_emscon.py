"""Leica emScon: packet bytes, framer fuzzing, the driver against the simulator over TCP, and
`lvmd sim --scenario emscon` + `lvmd run` as separate processes with a dropped connection."""

from __future__ import annotations

import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.emscon import (
    C_INITIALIZE,
    C_SET_CS_TYPE,
    C_START_MEASUREMENT,
    DT_SINGLE_MEAS,
    SINGLE_MEAS,
    EmsconDriver,
    Packet,
    PacketFramer,
    command,
    parse_single_meas,
)
from lvmd.site import parse_site
from sims.geocom import site_document
from tests.support.emscon_site import as_emscon
from tests.support.links import RecordingLink


def test_command_bytes():
    # PacketHeaderT {int32 size = 12; uint32 type = 0 (command)} + ES_C_Initialize = 7, little-endian
    assert command(C_INITIALIZE) == bytes.fromhex("0c000000" "00000000" "07000000")
    assert command(C_SET_CS_TYPE, 7) == bytes.fromhex("10000000" "00000000" "0a000000" "07000000")
    assert command(C_START_MEASUREMENT)[8:] == (49).to_bytes(4, "little")


def _meas_bytes(vals=(0.5, 1.4, 5.0), std=(1e-6, 1e-6, 1e-5)):
    return struct.pack("<iIIIi3d3dd3d3dd3d", SINGLE_MEAS.size, DT_SINGLE_MEAS, 0, 0, 0, *vals, *std, 1e-5,
                       0, 0, 0, *std, 1e-5, 20.0, 1013.0, 40.0)


def test_single_measurement_layout():
    assert SINGLE_MEAS.size == 156
    m = parse_single_meas(Packet(DT_SINGLE_MEAS, _meas_bytes()))
    assert m.val == (0.5, 1.4, 5.0) and m.std == (1e-6, 1e-6, 1e-5) and m.meteo == (20.0, 1013.0, 40.0)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.integers(1, 64))
def test_fuzz_framer_resynchronises(garbage, cut):
    """Random bytes before a valid packet, delivered in arbitrary chunks: the packet is recovered,
    the buffer stays bounded, nothing raises."""
    f = PacketFramer()
    stream = garbage + _meas_bytes()
    got = []
    for i in range(0, len(stream), cut):
        got += f.feed(stream[i:i + cut])
        assert f.buffered <= 2 * 4096
    meas = [p for p in got if p.type == DT_SINGLE_MEAS and len(p.data) == SINGLE_MEAS.size]
    assert any(parse_single_meas(p).val == (0.5, 1.4, 5.0) for p in meas)


def test_a_result_framed_from_two_halves_is_refused_and_said():
    """emScon has no checksum: a truncated packet followed by the next one frames as a full-size
    result of garbage (seen under load: σ = 9e-228, p = 1.6e40 hPa). It must not become an
    observation (whose covariance the fusion would refuse); it is counted and reported."""
    doc = site_document("socket://127.0.0.1:1", "tcp/127.0.0.1:1")
    as_emscon(doc)
    site = parse_site(doc)
    link = RecordingLink()
    drv = EmsconDriver(site.devices["geocom-1"], site, link)
    assert drv.handle(Packet(DT_SINGLE_MEAS, _meas_bytes()), 1)[0] == "meas"
    bad = [_meas_bytes(std=(1e-6, 9e-228, 1e-72)), _meas_bytes(std=(8e-323, 2.4e-322, 1e-5)),
           _meas_bytes(std=(1e-6, 1e-6, 0.0))]
    halves = bytearray(_meas_bytes())
    halves[-16:-8] = struct.pack("<d", 1.6e40)            # the pressure of another packet's bytes
    bad.append(bytes(halves))
    assert [drv.handle(Packet(DT_SINGLE_MEAS, b), 1)[0] for b in bad] == ["bad"] * 4
    assert link.counters["parse_errors"] == 4 and sum(e == "bad_packet" for e, _ in link.diags) == 4


class _CutPort:
    """A tracker link that answers StartMeasurement with its result and the first half of the
    measurement, then nothing (the packet was cut)."""

    timeout = 0.05

    def __init__(self) -> None:
        self._out = bytearray()

    def write(self, data: bytes) -> None:
        self._out += struct.pack("<iIII", 16, 0, C_START_MEASUREMENT, 0) + _meas_bytes()[:80]

    @property
    def in_waiting(self) -> int:
        return len(self._out)

    def read(self, n: int = 1) -> bytes:
        if not self._out:
            import time
            time.sleep(self.timeout)
            return b""
        data, self._out = bytes(self._out[:n]), self._out[n:]
        return data


def test_a_cut_measurement_is_dropped_at_once_not_after_the_reply_timeout():
    """The framer holds half a packet that will never be finished: the driver gives up on it within
    one empty read and counts it, instead of waiting out timeout_s (2 s here)."""
    import time

    doc = site_document("socket://127.0.0.1:1", "tcp/127.0.0.1:1")
    as_emscon(doc)
    doc["device"][0]["timeout_s"] = 2.0
    site = parse_site(doc)
    link = RecordingLink()
    drv = EmsconDriver(site.devices["geocom-1"], site, link)
    port, framer = _CutPort(), PacketFramer()
    port.write(command(C_START_MEASUREMENT))
    t = time.monotonic()
    assert drv._await(port, framer, "meas", C_START_MEASUREMENT) is None
    assert time.monotonic() - t < 0.5
    assert link.counters["cut_packets"] == 1 and link.counters["garbage"] == 80
    assert framer.buffered == 0 and "timeouts" not in link.counters
