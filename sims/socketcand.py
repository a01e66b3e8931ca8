"""A socketcand server (the ASCII CAN-over-TCP protocol python-can's `socketcand` interface speaks),
so CAN device simulators run in their own process and drivers use python-can unchanged.

Handshake as socketcand does it: the server says `< hi >`; the client asks `< open <bus> >`,
answered `< ok >`, then `< rawmode >`, answered `< ok >`. In raw mode the server sends
`< frame <id hex> <secs.usecs> <data hex> >` (3 hex digits for 11-bit ids, 8 for 29-bit) and the
client sends `< send <id> <dlc> <byte> … >`. Every connected client sees every frame, as on a bus.
"""

from __future__ import annotations

import contextlib
import socket
import time
from dataclasses import dataclass, field

from sims.transport import Listening


@dataclass
class _Client:
    sock: socket.socket
    state: str = "hi"
    rx: str = ""
    raw_since: float = 0.0


@dataclass
class SocketcandServer(Listening):
    host: str = "127.0.0.1"
    port: int = 0
    bus: str = "can0"
    server: socket.socket | None = None
    clients: list = field(default_factory=list)
    received: list = field(default_factory=list)  # (id, data) the clients sent
    sent: int = 0

    @property
    def url(self) -> str:
        return f"socketcand://{self.host}:{self.port}/{self.bus}"

    backlog = 8

    def drop_clients(self) -> None:
        for c in self.clients:
            with contextlib.suppress(OSError):
                c.sock.close()
        self.clients = []

    def unplug(self) -> None:
        self.drop_clients()
        if self.server is not None:
            self.server.close()
            self.server = None

    def _send(self, c: _Client, text: str) -> bool:
        try:
            c.sock.sendall(text.encode("ascii"))
            return True
        except OSError:
            return False

    def readable_fds(self) -> list[socket.socket]:
        """What `sims.transport.idle` waits on: the listener and every client."""
        return ([] if self.server is None else [self.server]) + [c.sock for c in self.clients]

    def poll(self) -> None:
        """Accept clients, run their handshakes, collect their `send` commands."""
        if self.server is None:
            return
        while True:
            try:
                s, _ = self.server.accept()
            except (BlockingIOError, OSError):
                break
            s.setblocking(False)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c = _Client(s)
            if self._send(c, "< hi >"):
                self.clients.append(c)
        alive = []
        for c in self.clients:
            ok = True
            try:
                while True:
                    chunk = c.sock.recv(4096)
                    if not chunk:
                        ok = False
                        break
                    c.rx += chunk.decode("ascii", "replace")
                    if len(c.rx) > 65536:
                        c.rx = c.rx[-4096:]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                ok = False
            while ok and "<" in c.rx and ">" in c.rx:
                a = c.rx.index("<")
                b = c.rx.index(">", a) if ">" in c.rx[a:] else -1
                if b < 0:
                    break
                words, c.rx = c.rx[a + 1 : b].split(), c.rx[b + 1 :]
                if c.state == "hi" and len(words) == 2 and words[0] == "open" and words[1] == self.bus:
                    c.state = "open"
                    ok = self._send(c, "< ok >")
                elif c.state == "open" and words == ["rawmode"]:
                    c.state, c.raw_since = "raw", time.monotonic()
                    ok = self._send(c, "< ok >")
                elif c.state == "raw" and words[:1] == ["send"] and len(words) >= 3:
                    with contextlib.suppress(ValueError):
                        self.received.append((int(words[1], 16), bytes(int(x, 16) for x in words[3:])))
                else:
                    ok = self._send(c, "< error >")
            if ok:
                alive.append(c)
            else:
                with contextlib.suppress(OSError):
                    c.sock.close()
        self.clients = alive

    def frame(self, can_id: int, data: bytes, t: float, extended: bool = False) -> None:
        """Send one CAN frame to every client in raw mode (nobody listening: the frame is lost)."""
        ident = f"{can_id:08X}" if extended else f"{can_id:03X}"
        text = f"< frame {ident} {t:.6f} {data.hex().upper()} >"
        now = time.monotonic()
        for c in self.clients:
            # python-can reads each handshake answer with one recv(): let it settle before frames
            if c.state == "raw" and now - c.raw_since > 0.15 and self._send(c, text):
                self.sent += 1
