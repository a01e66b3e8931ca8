"""OS transports simulated devices are served over: ptys for serial devices, TCP servers."""

from __future__ import annotations

import contextlib
import os
import select
import socket
import time
import tty


class PtyPort:
    """One simulated serial device: a pty whose slave is reachable through a stable symlink.

    `unplug` closes the pty (the reader sees EIO, as when a USB-serial adapter is pulled);
    `plug` makes a new one behind the same path."""

    def __init__(self, link_path: str) -> None:
        self.link_path = link_path
        self.master: int | None = None
        self.slave: int | None = None
        self.dropped_bytes = 0
        self._rx = bytearray()

    @property
    def plugged(self) -> bool:
        return self.master is not None

    def plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # a device line: no echo, no line editing
        os.set_blocking(master, False)
        tmp = self.link_path + ".new"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.link_path)
        self.master, self.slave = master, slave

    def unplug(self) -> None:
        for fd in (self.master, self.slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master = self.slave = None
        if os.path.lexists(self.link_path):
            os.unlink(self.link_path)

    def write(self, data: bytes) -> None:
        """Write like a UART: bytes nobody reads in time are lost, never block the world."""
        if self.master is None:
            self.dropped_bytes += len(data)
            return
        try:
            n = os.write(self.master, data)
            self.dropped_bytes += len(data) - n
        except (BlockingIOError, OSError):
            self.dropped_bytes += len(data)

    def readable_fds(self) -> list[int]:
        """What `idle` waits on: the master end (the slave stays open here, so a host that closes
        its end does not make it readable for ever)."""
        return [] if self.master is None else [self.master]

    def read_commands(self) -> list[str]:
        """Complete command lines the host sent (e.g. `G CF`)."""
        if self.master is None:
            return []
        try:
            while True:
                chunk = os.read(self.master, 1024)
                if not chunk:
                    break
                self._rx += chunk
                if len(self._rx) > 4096:
                    self._rx = self._rx[-1024:]
        except (BlockingIOError, OSError):
            pass
        return _split_lines(self._rx)


def listen(host: str, port: int, backlog: int = 1) -> socket.socket:
    """A non-blocking listening TCP socket (port 0: any free one)."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((host, port))
    srv.listen(backlog)
    srv.setblocking(False)
    return srv


def publish_truth(bus, site: str, target: str, x, t_ns: int, **extra) -> None:
    """Ground truth of a target on `lvm/@v1/<site>/truth/<target>` as lvm.point/1 (zero covariance)."""
    bus.put_json(
        bus.keys.truth(target),
        {
            "schema": "lvm.point/1",
            "site": site,
            "target": target,
            "t_ns": int(t_ns),
            "x": [float(v) for v in x],
            "cov": [[0.0] * 3 for _ in range(3)],
            "method": "truth",
            "sensors": [],
            "n_obs": 0,
            "dof": 0,
            "chi2": None,
            "s0": None,
            "iterations": 0,
            "verdict": "accepted",
            "checks": [],
            **extra,
        },
    )


class Listening:
    """The listening half of a simulated network device: `host`, `port` (0: any free one, fixed at
    `plug`), `server`; subclasses say their URL scheme and listen backlog."""

    scheme = "tcp"
    backlog = 1
    host: str
    port: int
    server: socket.socket | None

    @property
    def url(self) -> str:
        return f"{self.scheme}://{self.host}:{self.port}"

    @property
    def plugged(self) -> bool:
        return self.server is not None

    def plug(self) -> None:
        self.server = listen(self.host, self.port, backlog=self.backlog)
        self.port = self.server.getsockname()[1]


class TcpPort(Listening):
    """A TCP server for one client at a time (like an instrument's network interface), with the
    PtyPort interface: `write`, `read_commands`, `plug`/`unplug` (close and reopen the listener)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0) -> None:
        self.host, self.port = host, port
        self.server: socket.socket | None = None
        self.client: socket.socket | None = None
        self.dropped_bytes = 0
        self._rx = bytearray()

    scheme = "socket"

    def _accept(self) -> None:
        if self.server is None or self.client is not None:
            return
        try:
            c, _ = self.server.accept()
        except (BlockingIOError, OSError):
            return
        c.setblocking(False)
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.client = c
        self._rx.clear()

    def drop_client(self) -> None:
        """Close the current connection (the instrument resets its link)."""
        if self.client is not None:
            with contextlib.suppress(OSError):
                self.client.close()
            self.client = None

    def unplug(self) -> None:
        self.drop_client()
        if self.server is not None:
            self.server.close()
            self.server = None

    def write(self, data: bytes) -> None:
        self._accept()
        if self.client is None:
            self.dropped_bytes += len(data)
            return
        try:
            self.client.sendall(data)
        except OSError:
            self.dropped_bytes += len(data)
            self.drop_client()

    def readable_fds(self) -> list[socket.socket]:
        """What `idle` waits on: the client, or with none the listener (a client waiting to connect);
        not the listener while a client is served, which would stay readable for a second one."""
        sock = self.client if self.client is not None else self.server
        return [] if sock is None else [sock]

    def wait_readable(self, timeout_s: float) -> None:
        """Wait until the client sent something, a client is waiting to connect, or `timeout_s`:
        a request/response instrument answers when asked, not at its next poll."""
        fds = self.readable_fds()
        if not fds:
            time.sleep(timeout_s)
            return
        with contextlib.suppress(OSError, ValueError):
            select.select(fds, [], [], max(timeout_s, 0.0))

    def read_bytes(self) -> bytes:
        """Whatever the client sent since the last call (binary protocols)."""
        self._accept()
        if self.client is None:
            return b""
        out = bytearray()
        try:
            while True:
                chunk = self.client.recv(4096)
                if not chunk:
                    self.drop_client()
                    break
                out += chunk
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self.drop_client()
        return bytes(out)

    def read_commands(self) -> list[str]:
        self._accept()
        if self.client is None:
            return []
        try:
            while True:
                chunk = self.client.recv(4096)
                if not chunk:
                    self.drop_client()
                    break
                self._rx += chunk
                if len(self._rx) > 65536:
                    self._rx = self._rx[-4096:]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self.drop_client()
        return _split_lines(self._rx)


def _split_lines(buf: bytearray) -> list[str]:
    cmds = []
    while b"\n" in buf or b"\r" in buf:
        idx = min(i for i in (buf.find(b"\n"), buf.find(b"\r")) if i >= 0)
        cmd = bytes(buf[:idx]).strip().decode("ascii", "replace")
        del buf[: idx + 1]
        if cmd:
            cmds.append(cmd)
    return cmds


#: The longest a simulator's loop sleeps: how late it may see a stop, an unplug or a new client.
MAX_IDLE_S = 0.02


def idle(stop, ports, until_next_s: float) -> None:
    """Sleep until the loop's next event is due (`until_next_s`, at most MAX_IDLE_S), waking at once
    when a port has input: a command, a connecting client. (The loops polled every 1–2 ms: ≈ 2,500
    context switches a second per simulator, half a core for workshop-full; docs/performance.md.)"""
    wait = min(max(until_next_s, 0.0), MAX_IDLE_S)
    fds = [fd for p in ports for fd in p.readable_fds()]
    if not fds:
        stop.wait(wait)
        return
    try:
        select.select(fds, [], [], wait)
    except (OSError, ValueError):  # a port closed meanwhile: its owner notices at the next read
        stop.wait(wait)


def run_all(sims: list, stop, duration_s: float | None, site: str) -> None:
    """Run simulators side by side, each `sim.run(stop, duration_s=…, site=…)` in its own thread,
    until all end or `stop` is set (then `stop` is set for the others)."""
    import threading

    threads = [
        threading.Thread(
            target=s.run,
            args=(stop,),
            kwargs={"duration_s": duration_s, "site": site},
            daemon=True,
            name=type(s).__name__,
        )
        for s in sims
    ]
    for t in threads:
        t.start()
    for t in threads:
        while t.is_alive() and not stop.is_set():
            t.join(0.2)
    stop.set()
    for t in threads:
        t.join(3)
