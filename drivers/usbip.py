"""A pyusb backend that reaches USB devices over USB/IP (issue 31 item 6), so that a driver written
for pyusb runs unchanged against a device served from elsewhere: a simulator in CI, or a real
device exported by `usbipd` on another host.

The protocol is the Linux kernel's (Documentation/usb/usbip_protocol.rst, version 1.1.1), all
fields big-endian except the control setup packet, which is the USB bytes as they are:

- on a fresh TCP connection, OP_REQ_DEVLIST (8 bytes) → OP_REP_DEVLIST: a count, then per device
  a 312-byte record (sysfs path, bus id, bus and device numbers, speed, ids, classes, counts) and
  4 bytes per interface; the server closes;
- on another, OP_REQ_IMPORT with the bus id → OP_REP_IMPORT (status, the same 312 bytes); the
  connection then carries URBs: USBIP_CMD_SUBMIT (48-byte header: command, seqnum, devid,
  direction, endpoint; flags, buffer length, start frame, packet count, interval, setup), its OUT
  data, answered by USBIP_RET_SUBMIT (status, actual length, …) and its IN data; USBIP_CMD_UNLINK
  takes back a submission that has not completed (USBIP_RET_UNLINK answers; a RET_SUBMIT may have
  crossed it, and then its data is the caller's).

The device's descriptors are read as a host reads them, with GET_DESCRIPTOR on endpoint 0, and
parsed here (USB 2.0 §9.6). Reads time out as pyusb's do (`usb.core.USBTimeoutError`); a closed
connection is `usb.core.USBError` with errno ENODEV, which drivers treat as an unplugged device.
"""

from __future__ import annotations

import contextlib
import errno
import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import usb.backend
import usb.core

VERSION = 0x0111
OP_REQ_DEVLIST, OP_REP_DEVLIST = 0x8005, 0x0005
OP_REQ_IMPORT, OP_REP_IMPORT = 0x8003, 0x0003
CMD_SUBMIT, RET_SUBMIT, CMD_UNLINK, RET_UNLINK = 1, 2, 3, 4
OP = struct.Struct(">HHI")
DEVICE = struct.Struct(">256s32sIIIHHHBBBBBB")
BASIC = struct.Struct(">IIIII")
SUBMIT = struct.Struct(">Iiiii8s")
RET = struct.Struct(">iiiii8x")
UNLINK = struct.Struct(">I24x")
HEADER = 48
READ_AHEAD = 16  # interrupt IN transfers in flight per endpoint
BUSY_RETRY_S = 0.05  # between imports of a device the server still holds for a closed connection
NON_ISO = -1  # number_of_packets of a transfer that is not isochronous (0xffffffff)
_DEVICE_DESC = struct.Struct("<BBHBBBBHHHBBBB")
_CONFIG_DESC = struct.Struct("<BBHBBBBB")
_INTERFACE_DESC = struct.Struct("<BBBBBBBBB")
_ENDPOINT_DESC = struct.Struct("<BBBBHB")


class UsbipError(OSError):
    """The server's answer is not USB/IP, or it refused a request."""


@dataclass
class ExportedDevice:
    """One device of OP_REP_DEVLIST."""

    busid: str
    busnum: int
    devnum: int
    speed: int
    id_vendor: int
    id_product: int
    path: str = ""

    @property
    def devid(self) -> int:
        return self.busnum << 16 | self.devnum


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise usb.core.USBError("USB/IP connection closed", errno=errno.ENODEV)
        buf += chunk
    return bytes(buf)


def _connect(host: str, port: int, timeout_s: float) -> socket.socket:
    sock = socket.create_connection((host, port), timeout=timeout_s)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def _parse_device(record: bytes) -> ExportedDevice:
    path, busid, busnum, devnum, speed, vid, pid, *_ = DEVICE.unpack(record)
    return ExportedDevice(busid.split(b"\0")[0].decode(), busnum, devnum, speed, vid, pid,
                          path.split(b"\0")[0].decode())  # fmt: skip


def device_list(host: str, port: int, timeout_s: float = 2.0) -> list[ExportedDevice]:
    """OP_REQ_DEVLIST: the devices the server exports (module docstring)."""
    with _connect(host, port, timeout_s) as sock:
        sock.sendall(OP.pack(VERSION, OP_REQ_DEVLIST, 0))
        _, code, status = OP.unpack(_recv_exact(sock, OP.size))
        if code != OP_REP_DEVLIST or status:
            raise UsbipError(f"USB/IP server {host}:{port}: devlist answered code {code:04x} status {status}")
        (count,) = struct.unpack(">I", _recv_exact(sock, 4))
        out = []
        for _ in range(count):
            record = _recv_exact(sock, DEVICE.size)
            out.append(_parse_device(record))
            _recv_exact(sock, 4 * record[-1])  # the interfaces' class triples: the descriptors say more
        return out


@dataclass
class _Stream:
    """Interrupt IN transfers kept in flight on one endpoint (`READ_AHEAD` of them), as libusb's
    asynchronous transfers are: the device is polled while the caller is busy elsewhere, and a
    report that completes after a read timed out is the next read's (nothing is unlinked or lost)."""

    ep: int
    length: int
    cond: threading.Condition = field(default_factory=threading.Condition)
    done: deque = field(default_factory=deque)


@dataclass
class _Pending:
    done: threading.Event = field(default_factory=threading.Event)
    inbound: bool = True
    status: int = 0
    data: bytes = b""
    stream: _Stream | None = None


class UsbipLink:
    """An imported device's URB connection: submissions from any thread, answers demultiplexed by
    seqnum in a reader thread."""

    def __init__(self, host: str, port: int, dev: ExportedDevice, timeout_s: float = 2.0) -> None:
        self.dev = dev
        # a device released a moment ago (the descriptors' import of `find`, a lost session) is
        # busy until the server has seen that connection close: ask again for up to timeout_s
        deadline = time.monotonic() + timeout_s
        while True:
            self.sock = _connect(host, port, timeout_s)
            self.sock.sendall(OP.pack(VERSION, OP_REQ_IMPORT, 0) + dev.busid.encode().ljust(32, b"\0"))
            _, code, status = OP.unpack(_recv_exact(self.sock, OP.size))
            if code == OP_REP_IMPORT and not status:
                break
            self.sock.close()
            if code != OP_REP_IMPORT or time.monotonic() > deadline:
                raise usb.core.USBError(f"USB/IP import of {dev.busid} refused (status {status})", errno=errno.EBUSY)
            time.sleep(BUSY_RETRY_S)
        _recv_exact(self.sock, DEVICE.size)
        self.sock.settimeout(None)
        self._lock = threading.Lock()
        self._seq = 0
        self._pending: dict[int, _Pending] = {}
        self._inbound: dict[int, bool] = {}  # until its answer: whether a submission's answer carries data
        self._streams: dict[int, _Stream] = {}
        self.closed: str | None = None
        threading.Thread(target=self._reader, name=f"usbip-{dev.busid}", daemon=True).start()

    def _reader(self) -> None:
        try:
            while True:
                command, seq, *_ = BASIC.unpack(_recv_exact(self.sock, BASIC.size))
                if command == RET_SUBMIT:
                    status, length, *_ = RET.unpack(_recv_exact(self.sock, RET.size))
                    data = _recv_exact(self.sock, length) if length > 0 and self._inbound.pop(seq, True) else b""
                elif command == RET_UNLINK:
                    (status,) = struct.unpack(">i", _recv_exact(self.sock, 28)[:4])
                    data = b""
                else:
                    raise UsbipError(f"USB/IP answer with command {command}")
                p = self._pending.pop(seq, None)
                if p is None:
                    continue
                p.status, p.data = status, data
                p.done.set()
                if p.stream is not None:
                    with p.stream.cond:
                        p.stream.done.append((status, data))
                        p.stream.cond.notify_all()
                    if status == 0:
                        self._send(p.stream.ep, True, p.stream.length, bytes(8), b"", _Pending(stream=p.stream))
        except (OSError, UsbipError) as e:
            self.closed = str(e) or type(e).__name__
            for p in list(self._pending.values()):
                p.status = -errno.ENODEV
                p.done.set()
            for st in list(self._streams.values()):
                with st.cond:
                    st.cond.notify_all()

    def _send(self, ep: int, inbound: bool, length: int, setup: bytes, out: bytes, p: _Pending) -> int:
        with self._lock:
            self._seq += 1
            seq = self._seq
            self._pending[seq] = p
            self._inbound[seq] = inbound
            header = BASIC.pack(CMD_SUBMIT, seq, self.dev.devid, int(inbound), ep & 0x0F)
            header += SUBMIT.pack(0, length if inbound else len(out), 0, NON_ISO, 0, setup)
            try:
                self.sock.sendall(header + (b"" if inbound else out))
            except OSError as e:  # the server went away: as a device that was pulled
                self.closed = self.closed or str(e)
                raise usb.core.USBError(f"USB/IP device {self.dev.busid}: {e}", errno=errno.ENODEV) from None
        return seq

    def read_stream(self, ep: int, length: int, timeout_s: float | None) -> tuple[int, bytes]:
        """The next completed interrupt IN transfer of `ep` (module docstring's `_Stream`)."""
        st = self._streams.get(ep)
        if st is None:
            st = self._streams[ep] = _Stream(ep, length)
            for _ in range(READ_AHEAD):
                self._send(ep, True, length, bytes(8), b"", _Pending(stream=st))
        with st.cond:
            if not st.done and self.closed is None:
                st.cond.wait(timeout_s)
            if st.done:
                return st.done.popleft()
        if self.closed is not None:
            raise usb.core.USBError(f"USB/IP device {self.dev.busid}: {self.closed}", errno=errno.ENODEV)
        raise usb.core.USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)

    def submit(self, ep: int, inbound: bool, length: int, setup: bytes = bytes(8), out: bytes = b"",
               timeout_s: float | None = None) -> tuple[int, bytes]:  # fmt: skip
        """One URB: (status, IN data); USBTimeoutError when it has not completed in time."""
        if self.closed is not None:
            raise usb.core.USBError(f"USB/IP device {self.dev.busid}: {self.closed}", errno=errno.ENODEV)
        p = _Pending(inbound=inbound)
        seq = self._send(ep, inbound, length, setup, out, p)
        if not p.done.wait(timeout_s):
            self._unlink(seq, p)
        if p.status == -errno.ENODEV and self.closed is not None:
            raise usb.core.USBError(f"USB/IP device {self.dev.busid}: {self.closed}", errno=errno.ENODEV)
        return p.status, p.data

    def _unlink(self, seq: int, p: _Pending) -> None:
        """Take a timed-out URB back; if its RET_SUBMIT crossed the unlink, its data is kept."""
        u = _Pending()
        with self._lock:
            self._seq += 1
            useq = self._seq
            self._pending[useq] = u
            try:
                self.sock.sendall(BASIC.pack(CMD_UNLINK, useq, self.dev.devid, 0, 0) + UNLINK.pack(seq))
            except OSError as e:
                self.closed = self.closed or str(e)
                raise usb.core.USBError(f"USB/IP device {self.dev.busid}: {e}", errno=errno.ENODEV) from None
        u.done.wait(2.0)
        if p.done.is_set():
            return
        self._pending.pop(seq, None)
        raise usb.core.USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()


def parse_configuration(data: bytes) -> SimpleNamespace:
    """A configuration descriptor with its interfaces and endpoints (USB 2.0 §9.6.3-6); a class
    descriptor (HID's 0x21) is its interface's `extra_descriptors`."""
    fields = _CONFIG_DESC.unpack_from(data)
    names = ("bLength", "bDescriptorType", "wTotalLength", "bNumInterfaces", "bConfigurationValue",
             "iConfiguration", "bmAttributes", "bMaxPower")  # fmt: skip
    cfg = SimpleNamespace(**dict(zip(names, fields, strict=True)), extra_descriptors=[])
    settings: list[SimpleNamespace] = []
    k, intf = fields[0], None
    while k + 2 <= len(data):
        n, kind = data[k], data[k + 1]
        if n < 2:
            raise UsbipError(f"descriptor of length {n} at byte {k} of the configuration")
        if kind == 4:
            v = _INTERFACE_DESC.unpack_from(data, k)
            intf = SimpleNamespace(bLength=v[0], bDescriptorType=v[1], bInterfaceNumber=v[2],
                                   bAlternateSetting=v[3], bNumEndpoints=v[4], bInterfaceClass=v[5],
                                   bInterfaceSubClass=v[6], bInterfaceProtocol=v[7], iInterface=v[8],
                                   extra_descriptors=[], endpoints=[])  # fmt: skip
            settings.append(intf)
        elif kind == 5 and intf is not None:
            v = _ENDPOINT_DESC.unpack_from(data, k)
            intf.endpoints.append(SimpleNamespace(bLength=v[0], bDescriptorType=v[1], bEndpointAddress=v[2],
                                                  bmAttributes=v[3], wMaxPacketSize=v[4], bInterval=v[5], bRefresh=0,
                                                  bSynchAddress=0, extra_descriptors=[]))  # fmt: skip
        elif intf is not None:
            intf.extra_descriptors += list(data[k : k + n])
        k += n
    numbers = sorted({i.bInterfaceNumber for i in settings})
    # pyusb asks for interface `intf`, alternate setting `alt` by index
    cfg.interfaces = [[i for i in settings if i.bInterfaceNumber == n] for n in numbers]
    cfg.bNumInterfaces = len(numbers)
    return cfg


@dataclass
class _Device:
    """What enumerate_devices() hands pyusb: an exported device with its descriptors."""

    exported: ExportedDevice
    descriptor: SimpleNamespace
    configurations: list[SimpleNamespace]


class UsbipBackend(usb.backend.IBackend):
    """pyusb's backend over USB/IP (module docstring): `usb.core.find(backend=UsbipBackend(host, port))`."""

    def __init__(self, host: str, port: int, timeout_s: float = 2.0) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s

    def enumerate_devices(self) -> list[_Device]:
        out = []
        for exp in device_list(self.host, self.port, self.timeout_s):
            link = UsbipLink(self.host, self.port, exp, self.timeout_s)
            try:
                out.append(self._describe(link))
            finally:
                link.close()
        return out

    def _describe(self, link: UsbipLink) -> _Device:
        raw = self._get_descriptor(link, 1, 0, _DEVICE_DESC.size)
        v = _DEVICE_DESC.unpack(raw[: _DEVICE_DESC.size])
        names = ("bLength", "bDescriptorType", "bcdUSB", "bDeviceClass", "bDeviceSubClass", "bDeviceProtocol",
                 "bMaxPacketSize0", "idVendor", "idProduct", "bcdDevice", "iManufacturer", "iProduct",
                 "iSerialNumber", "bNumConfigurations")  # fmt: skip
        e = link.dev
        desc = SimpleNamespace(**dict(zip(names, v, strict=True)), bus=e.busnum, address=e.devnum, port_number=None,
                               port_numbers=None, speed=e.speed)  # fmt: skip
        configs = []
        for index in range(desc.bNumConfigurations):
            head = self._get_descriptor(link, 2, index, _CONFIG_DESC.size)
            total = struct.unpack_from("<H", head, 2)[0]
            configs.append(parse_configuration(self._get_descriptor(link, 2, index, total)))
        return _Device(e, desc, configs)

    def _get_descriptor(self, link: UsbipLink, kind: int, index: int, length: int) -> bytes:
        setup = struct.pack("<BBHHH", 0x80, 6, kind << 8 | index, 0, length)
        status, data = link.submit(0, True, length, setup, timeout_s=self.timeout_s)
        if status or len(data) < min(length, 2):
            raise UsbipError(f"GET_DESCRIPTOR {kind}/{index} of {link.dev.busid}: status {status}, {len(data)} bytes")
        return data

    def get_device_descriptor(self, dev: _Device) -> SimpleNamespace:
        return dev.descriptor

    def get_configuration_descriptor(self, dev: _Device, config: int) -> SimpleNamespace:
        return dev.configurations[config]

    def get_interface_descriptor(self, dev: _Device, intf: int, alt: int, config: int) -> SimpleNamespace:
        return dev.configurations[config].interfaces[intf][alt]

    def get_endpoint_descriptor(self, dev: _Device, ep: int, intf: int, alt: int, config: int) -> SimpleNamespace:
        return dev.configurations[config].interfaces[intf][alt].endpoints[ep]

    def open_device(self, dev: _Device) -> UsbipLink:
        return UsbipLink(self.host, self.port, dev.exported, self.timeout_s)

    def close_device(self, dev_handle: UsbipLink) -> None:
        dev_handle.close()

    def _control(self, h: UsbipLink, setup: bytes, inbound: bool, length: int, out: bytes, timeout_ms: int):
        status, data = h.submit(0, inbound, length, setup, out, timeout_ms / 1000 if timeout_ms else None)
        if status:
            raise usb.core.USBError(f"control transfer failed (status {status})", errno=-status if status < 0 else None)
        return data

    def set_configuration(self, dev_handle: UsbipLink, config_value: int) -> None:
        self._control(dev_handle, struct.pack("<BBHHH", 0, 9, config_value, 0, 0), False, 0, b"", 1000)
        dev_handle.configuration = config_value  # type: ignore[attr-defined]

    def get_configuration(self, dev_handle: UsbipLink) -> int:
        return int(self._control(dev_handle, struct.pack("<BBHHH", 0x80, 8, 0, 0, 1), True, 1, b"", 1000)[0])

    def set_interface_altsetting(self, dev_handle: UsbipLink, intf: int, altsetting: int) -> None:
        self._control(dev_handle, struct.pack("<BBHHH", 1, 11, altsetting, intf, 0), False, 0, b"", 1000)

    def claim_interface(self, dev_handle: UsbipLink, intf: int) -> None:
        """Nothing to claim: the import gave this connection the whole device."""

    def release_interface(self, dev_handle: UsbipLink, intf: int) -> None:
        """See claim_interface."""

    def _read(self, dev_handle: UsbipLink, ep: int, buff: Any, timeout: int) -> int:
        status, data = dev_handle.submit(ep, True, len(buff), timeout_s=timeout / 1000 if timeout else None)
        if status:
            raise usb.core.USBError(f"transfer on endpoint {ep:02x} failed (status {status})", errno=errno.EIO)
        buff[: len(data)] = type(buff)(buff.typecode, data)
        return len(data)

    def _write(self, dev_handle: UsbipLink, ep: int, data: Any, timeout: int) -> int:
        status, _ = dev_handle.submit(ep, False, 0, out=bytes(data), timeout_s=timeout / 1000 if timeout else None)
        if status:
            raise usb.core.USBError(f"transfer on endpoint {ep:02x} failed (status {status})", errno=errno.EIO)
        return len(data)

    def intr_read(self, dev_handle: UsbipLink, ep: int, intf: int, buff: Any, timeout: int) -> int:
        status, data = dev_handle.read_stream(ep, len(buff), timeout / 1000 if timeout else None)
        if status:
            raise usb.core.USBError(f"transfer on endpoint {ep:02x} failed (status {status})", errno=errno.EIO)
        buff[: len(data)] = type(buff)(buff.typecode, data)
        return len(data)

    def bulk_read(self, dev_handle: UsbipLink, ep: int, intf: int, buff: Any, timeout: int) -> int:
        return self._read(dev_handle, ep, buff, timeout)

    def intr_write(self, dev_handle: UsbipLink, ep: int, intf: int, data: Any, timeout: int) -> int:
        return self._write(dev_handle, ep, data, timeout)

    def bulk_write(self, dev_handle: UsbipLink, ep: int, intf: int, data: Any, timeout: int) -> int:
        return self._write(dev_handle, ep, data, timeout)

    def ctrl_transfer(self, dev_handle: UsbipLink, bmRequestType: int, bRequest: int, wValue: int, wIndex: int,
                      data: Any, timeout: int) -> Any:  # fmt: skip
        inbound = bool(bmRequestType & 0x80)
        n = len(data) * data.itemsize if data is not None else 0
        setup = struct.pack("<BBHHH", bmRequestType, bRequest, wValue, wIndex, n)
        got = self._control(dev_handle, setup, inbound, n, b"" if inbound else bytes(data), timeout)
        if not inbound:
            return n
        data[: len(got)] = type(data)(data.typecode, got)
        return len(got)

    def clear_halt(self, dev_handle: UsbipLink, ep: int) -> None:
        self._control(dev_handle, struct.pack("<BBHHH", 2, 1, 0, ep, 0), False, 0, b"", 1000)

    def reset_device(self, dev_handle: UsbipLink) -> None:
        """USB/IP has no reset a client can ask for."""

    def is_kernel_driver_active(self, dev_handle: UsbipLink, intf: int) -> bool:
        return False

    def detach_kernel_driver(self, dev_handle: UsbipLink, intf: int) -> None:
        """No kernel driver on this side of USB/IP."""

    def attach_kernel_driver(self, dev_handle: UsbipLink, intf: int) -> None:
        """See detach_kernel_driver."""
