"""Linux usbmon captures (issue 31 item 3): the pcap files `tcpdump -i usbmonN -w` and libsurvive's
`--usbmon-record` write, gzipped or not, read record by record, and the `.usbdevs` file beside one.

Format (Linux Documentation/usb/usbmon.rst, "binary interface", `struct usbmon_packet`; pcap's
LINKTYPE_USB_LINUX = 189 and LINKTYPE_USB_LINUX_MMAPPED = 220), every field in the capturing
host's byte order, which the pcap magic gives:

| offset | field |
| --- | --- |
| 0 | u64 URB id (a submission and its completion share it) |
| 8 | u8 event: `S` submission, `C` completion, `E` error |
| 9 | u8 transfer type: 0 isochronous, 1 interrupt, 2 control, 3 bulk |
| 10 | u8 endpoint, bit 7 the direction (IN) |
| 11 | u8 device address; 12: u16 bus |
| 14 | i8 flag_setup (0: the 8 setup bytes at 40 are valid); 15: i8 flag_data (0: data follow) |
| 16 | i64 seconds, 24: i32 µs (the URB's own time) |
| 28 | i32 status; 32: u32 URB length; 36: u32 captured length |
| 40 | 8 setup bytes (control submissions) or isochronous error count and descriptor count |
| 48 | (link type 220 only) i32 interval, i32 start frame, u32 transfer flags, u32 descriptors |

then, with link type 220, 16 bytes per isochronous descriptor, then the data. Nothing here knows
what the bytes mean; the Lighthouse driver does.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from lvmd.errors import LvmdError

LINKTYPE_USB_LINUX = 189
LINKTYPE_USB_LINUX_MMAPPED = 220
HEADER_BYTES = {LINKTYPE_USB_LINUX: 48, LINKTYPE_USB_LINUX_MMAPPED: 64}
TRANSFERS = ("isochronous", "interrupt", "control", "bulk")
#: pcap magic → (byte order, nanosecond timestamps)
MAGICS = {0xA1B2C3D4: ("<", False), 0xA1B23C4D: ("<", True), 0xD4C3B2A1: (">", False), 0x4D3CB2A1: (">", True)}
#: A record longer than this is not a usbmon record (usbmon captures at most a few hundred kB per URB).
MAX_RECORD_BYTES = 16 * 1024 * 1024


class CaptureError(LvmdError, ValueError):
    """A capture that cannot be read past some point; the message names the file, the record and
    its byte offset in the (decompressed) capture. Records before it were read."""


@dataclass(frozen=True)
class UsbRecord:
    """One usbmon event of a capture."""

    index: int  # 0-based record number in the capture
    t_ns: int  # the URB's time (usbmon's seconds and µs), ns since the Unix epoch
    urb_id: int
    event: str  # "S", "C" or "E"
    transfer: str  # one of TRANSFERS
    endpoint: int  # with bit 7 the direction: 0x81 is endpoint 1 IN
    device: int
    bus: int
    setup: bytes | None  # the 8 setup bytes of a control submission
    status: int
    length: int  # the URB's length (submitted, or completed)
    data: bytes  # the captured data (possibly fewer bytes than `length`: the capture's snap length)

    @property
    def inbound(self) -> bool:
        return bool(self.endpoint & 0x80)


@dataclass(frozen=True)
class UsbDevice:
    """A line of libsurvive's `.usbdevs` file: `vid pid bus address codename` (decimal)."""

    vid: int
    pid: int
    bus: int
    address: int
    codename: str


def _open(path: str | Path) -> bytes:
    p = Path(path)
    raw = p.read_bytes()
    if raw[:2] != b"\x1f\x8b":
        return raw
    # fed in pieces, so that a stream cut short or corrupt still gives what it holds (the records then
    # say where the capture ends); concatenated gzip members are read one after the other
    chunks: list[bytes] = []
    d = zlib.decompressobj(16 + zlib.MAX_WBITS)
    pos = 0
    try:
        while pos < len(raw):
            chunks.append(d.decompress(raw[pos : pos + (1 << 16)]))
            pos += 1 << 16
            if d.eof and d.unused_data:
                rest, d = d.unused_data, zlib.decompressobj(16 + zlib.MAX_WBITS)
                chunks.append(d.decompress(rest))
    except zlib.error as e:
        if not any(chunks):
            raise CaptureError(f"{p}: not a readable gzip stream ({e})") from None
    return b"".join(chunks)


def read_usbmon(path: str | Path) -> Iterator[UsbRecord]:
    """The records of a usbmon capture in order. A truncated or corrupt capture raises
    CaptureError at the first record that cannot be read, after yielding every one before it."""
    data = _open(path)
    if len(data) < 24:
        raise CaptureError(f"{path}: {len(data)} bytes: not a pcap capture (its header has 24)")
    magic = struct.unpack("<I", data[:4])[0]
    if magic not in MAGICS:
        hint = " (a pcapng file: convert it with `editcap -F pcap`)" if magic == 0x0A0D0D0A else ""
        raise CaptureError(f"{path}: magic {magic:#010x} is not pcap's{hint}")
    order, _ = MAGICS[magic]
    _, _, _, _, _, linktype = struct.unpack(order + "HHiIII", data[4:24])
    if linktype not in HEADER_BYTES:
        raise CaptureError(f"{path}: link type {linktype}, not a usbmon capture (189 or 220: `tcpdump -i usbmonN -w`)")
    head = HEADER_BYTES[linktype]
    rec_header = struct.Struct(order + "IIII")
    usb = struct.Struct(order + "QBBBBHbbqiiII8s")
    iso = struct.Struct(order + "iiII")
    off, index = 24, 0
    while off < len(data):
        where = f"{path}: record {index} (byte {off})"
        if off + 16 > len(data):
            raise CaptureError(f"{where}: the capture ends inside its pcap header")
        _, _, incl, _ = rec_header.unpack_from(data, off)
        if incl > MAX_RECORD_BYTES or incl < head:
            raise CaptureError(
                f"{where}: captured length {incl} is not that of a usbmon record ({head} to {MAX_RECORD_BYTES} bytes)"
            )
        if off + 16 + incl > len(data):
            raise CaptureError(
                f"{where}: the capture ends inside the record ({incl} bytes announced, {len(data) - off - 16} there)"
            )
        body = data[off + 16 : off + 16 + incl]
        (urb, ev, xfer, ep, dev, bus, flag_setup, _flag_data, sec, usec, status, length, len_cap,
         setup) = usb.unpack_from(body, 0)  # fmt: skip
        if chr(ev) not in "SCE" or xfer > 3:
            raise CaptureError(f"{where}: event {ev:#04x}, transfer type {xfer}: not a usbmon record")
        ndesc = iso.unpack_from(body, 48)[3] if head == 64 else 0
        start = head + (16 * ndesc if xfer == 0 else 0)
        payload = body[start:]
        if len(payload) > len_cap:
            payload = payload[:len_cap]
        yield UsbRecord(
            index=index,
            t_ns=sec * 1_000_000_000 + usec * 1000,
            urb_id=urb,
            event=chr(ev),
            transfer=TRANSFERS[xfer],
            endpoint=ep,
            device=dev,
            bus=bus,
            setup=setup if flag_setup == 0 and xfer == 2 and chr(ev) == "S" else None,
            status=status,
            length=length,
            data=payload,
        )
        off += 16 + incl
        index += 1


def read_usbdevs(path: str | Path) -> list[UsbDevice]:
    """libsurvive's device list beside a capture (`CAPTURE.usbdevs`); a bad line names its number."""
    out = []
    for n, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        try:
            vid, pid, bus, address = (int(v) for v in parts[:4])
            codename = parts[4]
        except (ValueError, IndexError):
            raise CaptureError(f"{path}: line {n}: expected `vid pid bus address codename`, got {line!r}") from None
        out.append(UsbDevice(vid, pid, bus, address, codename))
    return out
