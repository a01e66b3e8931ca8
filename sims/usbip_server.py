"""A USB/IP server for simulated USB devices (issue 31 item 6): what a real device's host exports
with `usbipd`, here for a gadget written in Python, so that a pyusb driver talks to it through
drivers/usbip.py exactly as through libusb (Linux's Documentation/usb/usbip_protocol.rst; the
structures are written here again, from that document: a simulator does not import its driver).

A `Gadget` answers control requests and queues its IN endpoints' reports; an interrupt IN
submission is answered at once when a report is queued, else parked until one is (a real HID
device NAKs until it has a report). While a host has the device imported, a queue holds at most
`QUEUE_REPORTS`; older reports are dropped and counted (`dropped`), as a device's buffer overflows
when the host does not poll; with no host, a report is dropped at once.

`unplug()` closes every connection and hides the device from OP_REQ_DEVLIST until `plug()`: the
driver sees a device that went away and comes back.
"""

from __future__ import annotations

import contextlib
import errno
import socket
import struct
import threading
from collections import deque
from dataclasses import dataclass, field

USBIP_VERSION = 0x0111
REQ_DEVLIST, REP_DEVLIST, REQ_IMPORT, REP_IMPORT = 0x8005, 0x0005, 0x8003, 0x0003
SUBMIT, RET_SUBMIT, UNLINK, RET_UNLINK = 1, 2, 3, 4
_OP = struct.Struct(">HHI")
_RECORD = struct.Struct(">256s32sIIIHHHBBBBBB")  # 312 bytes: the device as DEVLIST and IMPORT describe it
_CMD = struct.Struct(">IIIIIIiiii8s")  # the 48-byte CMD_SUBMIT header
_RET = struct.Struct(">IIIIIiiiii8x")
_UNLINK_CMD = struct.Struct(">IIIIII24x")
_UNLINK_RET = struct.Struct(">IIIIIi24x")
STALL = -errno.EPIPE  # the status of a request the device does not support
QUEUE_REPORTS = 8
SPEED_FULL = 2


@dataclass
class Gadget:
    """One simulated device: its descriptors, its control requests, its IN endpoints' reports."""

    busid: str
    busnum: int
    devnum: int
    device_descriptor: bytes
    configuration: bytes  # the whole configuration descriptor (interfaces, class descriptors, endpoints)
    interfaces: list[tuple[int, int, int]]  # (class, subclass, protocol) of each
    speed: int = SPEED_FULL
    queues: dict[int, deque] = field(default_factory=dict)
    dropped: int = 0

    def control(self, setup: bytes, out: bytes) -> tuple[int, bytes]:
        """A control request (its 8 setup bytes, its OUT data) → (status, IN data); the standard
        descriptors and configuration requests here, the rest is the subclass's `request`."""
        rtype, req, value, index, length = struct.unpack("<BBHHH", setup)
        if rtype == 0x80 and req == 6:  # GET_DESCRIPTOR
            kind = value >> 8
            data = {1: self.device_descriptor, 2: self.configuration}.get(kind)
            if data is None:
                return STALL, b""
            return 0, data[:length]
        if rtype == 0x00 and req == 9:  # SET_CONFIGURATION
            return 0, b""
        if rtype == 0x80 and req == 8:  # GET_CONFIGURATION
            return 0, b"\x01"[:length]
        return self.request(rtype, req, value, index, length, out)

    def request(self, rtype: int, req: int, value: int, index: int, length: int, out: bytes) -> tuple[int, bytes]:
        return STALL, b""

    def record(self) -> bytes:
        d = self.device_descriptor
        vid, pid, bcd = struct.unpack_from("<HHH", d, 8)
        return _RECORD.pack(f"/sys/devices/lvmd-sim/{self.busid}".encode(), self.busid.encode(), self.busnum,
                            self.devnum, self.speed, vid, pid, bcd, d[4], d[5], d[6], 1, d[17],
                            len(self.interfaces))  # fmt: skip


class UsbipServer:
    """Serves gadgets on a TCP port (module docstring); `push(gadget, ep, report)` queues a report."""

    def __init__(self, gadgets: list[Gadget], host: str = "127.0.0.1", port: int = 0) -> None:
        self.gadgets = {g.busid: g for g in gadgets}
        self.sock = socket.create_server((host, port))
        self.host, self.port = host, self.sock.getsockname()[1]
        self._lock = threading.Condition()
        self._plugged = {g.busid: True for g in gadgets}
        self._conns: dict[str, socket.socket] = {}
        self._parked: dict[tuple[str, int], deque] = {}  # (busid, ep) → [(conn, seqnum, length)]
        self._stop = threading.Event()
        threading.Thread(target=self._accept, name="usbip-server", daemon=True).start()

    @property
    def url(self) -> str:
        return f"usbip://{self.host}:{self.port}"

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        try:
            _, code, _ = _OP.unpack(_exact(conn, _OP.size))
            if code == REQ_DEVLIST:
                with self._lock:
                    shown = [g for g in self.gadgets.values() if self._plugged[g.busid]]
                body = b"".join(g.record() + b"".join(bytes([*i, 0]) for i in g.interfaces) for g in shown)
                conn.sendall(_OP.pack(USBIP_VERSION, REP_DEVLIST, 0) + struct.pack(">I", len(shown)) + body)
                conn.close()
            elif code == REQ_IMPORT:
                busid = _exact(conn, 32).split(b"\0")[0].decode()
                self._import(conn, busid)
            else:
                conn.close()
        except OSError:
            conn.close()

    def _import(self, conn: socket.socket, busid: str) -> None:
        g = self.gadgets.get(busid)
        with self._lock:
            ok = g is not None and self._plugged[busid] and busid not in self._conns
            if ok:
                self._conns[busid] = conn
        if not ok or g is None:
            conn.sendall(_OP.pack(USBIP_VERSION, REP_IMPORT, 1))
            conn.close()
            return
        conn.sendall(_OP.pack(USBIP_VERSION, REP_IMPORT, 0) + g.record())
        try:
            self._urbs(conn, g)
        except OSError:
            pass
        finally:
            self._drop(busid, conn)

    def _urbs(self, conn: socket.socket, g: Gadget) -> None:
        while True:
            head = _exact(conn, 48)
            command = struct.unpack_from(">I", head)[0]
            if command == UNLINK:
                _, seq, _, _, _, victim = _UNLINK_CMD.unpack(head)
                with self._lock:
                    found = self._unpark(g.busid, conn, victim)
                    conn.sendall(_UNLINK_RET.pack(RET_UNLINK, seq, 0, 0, 0, -errno.ECONNRESET if found else 0))
                continue
            if command != SUBMIT:
                raise OSError(f"USB/IP command {command}")
            _, seq, _, inbound, ep, _, length, _, _, _, setup = _CMD.unpack(head)
            out = b"" if inbound else _exact(conn, length)
            if ep == 0:
                status, data = g.control(setup, out)
                with self._lock:  # every send on a connection under one lock: push() answers too
                    conn.sendall(_RET.pack(RET_SUBMIT, seq, 0, 0, 0, status, len(data), 0, -1, 0) + data)
            elif inbound:
                with self._lock:
                    q = g.queues.get(0x80 | ep)
                    if q:
                        self._answer(conn, seq, q.popleft()[:length])
                    else:
                        self._parked.setdefault((g.busid, 0x80 | ep), deque()).append((conn, seq, length))
            else:
                with self._lock:
                    conn.sendall(_RET.pack(RET_SUBMIT, seq, 0, 0, 0, 0, len(out), 0, -1, 0))

    @staticmethod
    def _answer(conn: socket.socket, seq: int, data: bytes) -> None:
        conn.sendall(_RET.pack(RET_SUBMIT, seq, 0, 0, 0, 0, len(data), 0, -1, 0) + data)

    def _unpark(self, busid: str, conn: socket.socket, victim: int) -> bool:
        for (bid, _), waiting in self._parked.items():
            for item in list(waiting):
                if bid == busid and item[0] is conn and item[1] == victim:
                    waiting.remove(item)
                    return True
        return False

    def push(self, g: Gadget, ep: int, report: bytes) -> None:
        """The gadget has a report on IN endpoint `ep` (0x81…): to a parked submission, else queued."""
        with self._lock:
            if not self._plugged[g.busid] or g.busid not in self._conns:
                return  # no host: nothing polls the endpoint, the report is gone (a device NAKs, then drops)
            waiting = self._parked.get((g.busid, ep))
            while waiting:
                conn, seq, length = waiting.popleft()
                with contextlib.suppress(OSError):
                    self._answer(conn, seq, report[:length])
                    return
            q = g.queues.setdefault(ep, deque())
            if len(q) >= QUEUE_REPORTS:
                q.popleft()
                g.dropped += 1
            q.append(report)

    def _drop(self, busid: str, conn: socket.socket) -> None:
        with self._lock:
            if self._conns.get(busid) is conn:
                del self._conns[busid]
            for (bid, _), waiting in self._parked.items():
                if bid == busid:
                    waiting.clear()
            self.gadgets[busid].queues.clear()
        with contextlib.suppress(OSError):
            conn.close()

    def unplug(self, g: Gadget) -> None:
        with self._lock:
            self._plugged[g.busid] = False
            conn = self._conns.get(g.busid)
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)

    def plug(self, g: Gadget) -> None:
        with self._lock:
            self._plugged[g.busid] = True

    def close(self) -> None:
        self._stop.set()
        for g in self.gadgets.values():
            self.unplug(g)
        self.sock.close()


def _exact(conn: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = conn.recv(n - len(buf))
        if not chunk:
            raise OSError("connection closed")
        buf += chunk
    return bytes(buf)
