"""drivers/usbmon.py (issue 31 item 3): the shared real captures read whole, as their README counts
them; both link types; a truncated or corrupt capture is an error naming the record, with every
record before it read; random bytes are refused with a CaptureError, never another exception."""

from __future__ import annotations

import gzip
import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.usbmon import CaptureError, read_usbdevs, read_usbmon

DATA = Path(__file__).resolve().parents[2] / "data" / "lighthouse"


@pytest.mark.parametrize(("name", "records", "seconds", "addresses"), [
    ("lh2_test_cal", 11_336, 18.9, {8}),
    ("index-lhv1", 41_965, 11.1, {121, 123, 124}),
])
def test_the_shared_captures_read_as_their_readme_counts_them(name, records, seconds, addresses):
    recs = list(read_usbmon(DATA / f"{name}.pcap.gz"))
    assert len(recs) == records
    assert round((recs[-1].t_ns - recs[0].t_ns) / 1e9, 1) == seconds
    assert [r.index for r in recs] == list(range(records))
    devs = read_usbdevs(DATA / f"{name}.pcap.gz.usbdevs")
    assert {d.address for d in devs} == addresses and all(d.vid == 0x28DE for d in devs)
    # the light and IMU reports come on interrupt IN endpoints; control transfers carry setup bytes
    inbound = [r for r in recs if r.transfer == "interrupt" and r.event == "C" and r.data]
    assert inbound and all(r.inbound for r in inbound) and {r.device for r in inbound} <= addresses
    control = [r for r in recs if r.transfer == "control" and r.event == "S"]
    assert control and all(r.setup is not None and len(r.setup) == 8 for r in control)


def _capture(linktype: int, bodies: list[bytes]) -> bytes:
    out = struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, linktype)
    for k, b in enumerate(bodies):
        out += struct.pack("<IIII", 1_700_000_000 + k, 0, len(b), len(b)) + b
    return out


def _usb(head: int, k: int, data: bytes, ev: bytes = b"C") -> bytes:
    h = struct.pack("<QcBBBHbbqiiII8s", 1000 + k, ev, 1, 0x81, 5, 2, 1, 0, 1_700_000_000 + k, 250, 0, len(data),
                    len(data), b"\0" * 8)
    return h + (struct.pack("<iiII", 4, 0, 0, 0) if head == 64 else b"") + data


@pytest.mark.parametrize("linktype", [189, 220])
def test_both_link_types(tmp_path, linktype):
    head = 48 if linktype == 189 else 64
    p = tmp_path / "c.pcap"
    p.write_bytes(_capture(linktype, [_usb(head, k, bytes([k]) * (k + 1)) for k in range(3)]))
    recs = list(read_usbmon(p))
    assert [r.data for r in recs] == [b"\x00", b"\x01\x01", b"\x02\x02\x02"]
    assert recs[1].t_ns == (1_700_000_000 + 1) * 10**9 + 250_000 and recs[1].endpoint == 0x81
    assert recs[0].transfer == "interrupt" and recs[0].event == "C" and recs[0].bus == 2 and recs[0].device == 5


def test_a_truncated_capture_names_the_record_and_keeps_what_came_before(tmp_path):
    whole = gzip.decompress((DATA / "lh2_test_cal.pcap.gz").read_bytes())
    cut = tmp_path / "cut.pcap"
    cut.write_bytes(whole[: len(whole) // 2])
    got = []
    with pytest.raises(CaptureError) as e:
        got.extend(read_usbmon(cut))
    assert f"record {len(got)} (byte " in str(e.value) and "the capture ends inside" in str(e.value)
    assert 5000 < len(got) < 6000
    # a gzip file cut short: the same, at the record where the decompressed bytes end
    gz = (DATA / "lh2_test_cal.pcap.gz").read_bytes()
    short = tmp_path / "short.pcap.gz"
    short.write_bytes(gz[: len(gz) // 3])
    got2 = []
    with pytest.raises(CaptureError, match=r"record \d+ \(byte \d+\)"):
        got2.extend(read_usbmon(short))
    assert len(got2) > 1000 and got2 == list(read_usbmon(DATA / "lh2_test_cal.pcap.gz"))[: len(got2)]


def test_corrupt_and_foreign_files_are_refused_by_name(tmp_path):
    bad = tmp_path / "bad.pcap"
    bodies = [_usb(64, 0, b"ok"), _usb(64, 1, b"x")]
    raw = bytearray(_capture(220, bodies))
    raw[24 + 16 + len(bodies[0]) + 16 + 8] = ord("Z")  # record 1's event byte
    bad.write_bytes(bytes(raw))
    got = []
    with pytest.raises(CaptureError, match=r"record 1 \(byte \d+\): event 0x5a"):
        got.extend(read_usbmon(bad))
    assert len(got) == 1
    for content, message in [(b"\x0a\x0d\x0d\x0a" + b"\0" * 40, "pcapng"), (b"hello", "not a pcap capture"),
                             (_capture(1, []), "link type 1, not a usbmon capture")]:
        bad.write_bytes(content)
        with pytest.raises(CaptureError, match=message):
            list(read_usbmon(bad))
    devs = tmp_path / "c.usbdevs"
    devs.write_text("10462 8960 1 8 T2\n10462 x\n")
    with pytest.raises(CaptureError, match="line 2"):
        read_usbdevs(devs)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_after_a_valid_header_are_refused_cleanly(tail):
    import tempfile

    with tempfile.NamedTemporaryFile(suffix=".pcap") as f:
        f.write(_capture(220, []) + tail)
        f.flush()
        try:
            for _ in read_usbmon(f.name):
                pass
        except CaptureError:
            pass
