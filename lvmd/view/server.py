"""The view's HTTP server (the standard library's `http.server`: one page, a JSON snapshot and an
event stream need nothing more, and a dependency less is one less thing to patch on a shop-floor
PC). Read-only: GET and HEAD only.

- `/` and `/static/<file>`: the page and its assets, from this package (no CDN, no web fonts);
- `/api/state`: the whole view as JSON (`ViewState.snapshot`, plus the server's own counters);
- `/events`: Server-Sent Events: `state` (the snapshot) first, then a `frame` (what changed) at most
  `rate_hz` times a second. A browser that cannot keep up is dropped, not buffered: each client has
  a queue of QUEUE_FRAMES frames, and a socket write that blocks WRITE_TIMEOUT_S ends it too.
  The browser's EventSource reconnects by itself (`retry:` below) and gets a fresh snapshot.

Bound to loopback by default; `lvmd view` binds elsewhere only with --allow-remote and a token,
given once as `?token=` (then kept in a cookie) or as `Authorization: Bearer`."""

from __future__ import annotations

import contextlib
import hmac
import http.server
import ipaddress
import json
import logging
import math
import queue
import socket
import threading
import time
from importlib import resources
from typing import Any
from urllib.parse import parse_qs, urlsplit

from lvmd.view.state import ViewState

log = logging.getLogger("lvmd.view")

QUEUE_FRAMES = 64
WRITE_TIMEOUT_S = 5.0
KEEPALIVE_S = 10.0
#: with nothing new, a frame (feed ages, counters) still goes out this often
IDLE_FRAME_S = 0.5
MAX_CLIENTS = 32
RETRY_MS = 1000
COOKIE = "lvmd_view_token"
TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
}
#: everything from this origin, nothing inline, nothing elsewhere (no request leaves the host)
CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; img-src 'self' data:; "
    "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def static_files() -> dict[str, bytes]:
    """The page's assets, read once from the package (lvmd/view/static)."""
    root = resources.files("lvmd.view") / "static"
    return {p.name: p.read_bytes() for p in root.iterdir() if p.is_file() and "." + p.name.rsplit(".", 1)[-1] in TYPES}


class Client:
    """One /events connection: a bounded queue of encoded frames."""

    def __init__(self, peer: str) -> None:
        self.peer = peer
        self.queue: queue.Queue[bytes | None] = queue.Queue(maxsize=QUEUE_FRAMES)
        self.dropped = False
        self.sent = 0

    def offer(self, data: bytes) -> bool:
        """Queue a frame; False (and the client marked dropped) when its queue is full."""
        if self.dropped:
            return False
        try:
            self.queue.put_nowait(data)
            return True
        except queue.Full:
            self.end()
            return False

    def end(self) -> None:
        self.dropped = True
        while True:  # make room for the sentinel: the frames will not be sent anyway
            try:
                self.queue.get_nowait()
            except queue.Empty:
                break
        with contextlib.suppress(queue.Full):  # just emptied
            self.queue.put_nowait(None)


class ViewServer:
    """`state` served on host:port; `start()` runs the HTTP server and the frame loop in threads."""

    def __init__(
        self,
        state: ViewState,
        host: str = "127.0.0.1",
        port: int = 8080,
        token: str | None = None,
        rate_hz: float = 30.0,
        settings: dict[str, Any] | None = None,
    ) -> None:
        if not is_loopback(host) and not token:
            raise ValueError(f"binding {host} (not loopback) needs a token")
        self.state = state
        self.token = token
        self.rate_hz = rate_hz
        self.settings = settings or {}
        self.files = static_files()
        self.clients: list[Client] = []
        self.lock = threading.Lock()
        self.stats = {"frames": 0, "bytes_sent": 0, "clients_total": 0, "dropped_slow": 0, "refused": 0}
        self._stop = threading.Event()
        server_class = _Server6 if ":" in host else http.server.ThreadingHTTPServer
        self.httpd = server_class((host, port), _handler(self))
        self.httpd.daemon_threads = True
        self._threads: list[threading.Thread] = []

    @property
    def address(self) -> tuple[str, int]:
        host, port = self.httpd.server_address[:2]
        return str(host), int(port)

    @property
    def url(self) -> str:
        host, port = self.address
        shown = f"[{host}]" if ":" in host else host
        return f"http://{shown}:{port}/" + (f"?token={self.token}" if self.token else "")

    def start(self) -> None:
        for name, target in (("view-http", self.httpd.serve_forever), ("view-frames", self._frames)):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        with self.lock:
            for c in self.clients:
                c.end()
        self.httpd.shutdown()
        self.httpd.server_close()
        for t in self._threads:
            t.join(timeout=5)

    def server_stats(self) -> dict[str, Any]:
        with self.lock:
            return {**self.stats, "clients": len(self.clients), "rate_hz": self.rate_hz}

    def snapshot(self) -> dict[str, Any]:
        snap = self.state.snapshot()
        snap["server"] = self.server_stats()
        snap["settings"] = self.settings
        return snap

    # -- the frame loop ----------------------------------------------------------------------------
    def _frames(self) -> None:
        period = 1.0 / self.rate_hz
        last_sent = 0.0
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0:  # fell behind (a busy host): skip ahead rather than burst
                next_t = time.monotonic()
            elif self._stop.wait(delay):
                break
            try:
                frame = self.state.frame()
                news = frame["points"] or any(k in frame for k in ("scene", "diag", "devices", "calibration"))
                if not news and time.monotonic() - last_sent < IDLE_FRAME_S:
                    continue
                frame["server"] = self.server_stats()
                self.broadcast("frame", frame)
                last_sent = time.monotonic()
            except Exception:  # the loop must outlive a bad sample's surprise
                log.exception("building a view frame failed")

    def broadcast(self, event: str, obj: dict[str, Any]) -> None:
        data = sse(event, obj)
        with self.lock:
            self.stats["frames"] += 1
            for c in list(self.clients):
                if not c.offer(data):
                    self.stats["dropped_slow"] += 1
                    self.clients.remove(c)
                    log.warning("view: dropped %s: %d frames behind", c.peer, QUEUE_FRAMES)

    # -- clients --------------------------------------------------------------------------------
    def add_client(self, peer: str) -> Client | None:
        with self.lock:
            if len(self.clients) >= MAX_CLIENTS:
                self.stats["refused"] += 1
                return None
            c = Client(peer)
            self.clients.append(c)
            self.stats["clients_total"] += 1
            log.info("view: %s connected (%d viewer(s))", peer, len(self.clients))
            return c

    def remove_client(self, c: Client) -> None:
        with self.lock:
            if c in self.clients:
                self.clients.remove(c)
            n = len(self.clients)
        log.info("view: %s left (%d viewer(s))", c.peer, n)

    def authorised(self, query: dict[str, list[str]], headers) -> tuple[bool, bool]:
        """(allowed, set the cookie): the token from ?token=, the Authorization header or the cookie."""
        if not self.token:
            return True, False
        given = (query.get("token") or [""])[0]
        if given and _same(given, self.token):
            return True, True
        auth = headers.get("Authorization", "")
        if auth.startswith("Bearer ") and _same(auth[7:], self.token):
            return True, False
        for part in headers.get("Cookie", "").split(";"):
            k, _, v = part.strip().partition("=")
            if k == COOKIE and _same(v, self.token):
                return True, False
        return False, False


def _same(given: str, token: str) -> bool:
    """Constant-time comparison; as bytes, so that a non-ASCII guess is refused, not an error."""
    return hmac.compare_digest(given.encode("utf-8", "surrogateescape"), token.encode())


class _Server6(http.server.ThreadingHTTPServer):
    address_family = socket.AF_INET6


def sse(event: str, obj: dict[str, Any]) -> bytes:
    """One Server-Sent Event (one `data:` line: the JSON has no newline)."""
    return f"event: {event}\ndata: {to_json(obj)}\n\n".encode()


def to_json(obj: Any) -> str:
    """Strict JSON for the browser: a NaN or infinity (the feeds refuse them on the wire, but a
    summary can overflow, e.g. U of a covariance near the float limit) becomes null instead of
    text that JSON.parse refuses."""
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=str)
    except ValueError:
        return json.dumps(_finite(obj), separators=(",", ":"), allow_nan=False, default=str)


def _finite(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    return v


class ViewHandler(http.server.BaseHTTPRequestHandler):
    """One request to the view (`server_view`, its ViewServer, is set by `_handler`)."""

    server_view: ViewServer
    server_version = "lvmd-view"
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s %s", self.address_string(), format % args)

    def do_HEAD(self) -> None:
        self._route(head=True)

    def do_GET(self) -> None:
        self._route(head=False)

    def _refuse_write(self) -> None:
        self._send(405, b"lvmd view is read-only\n", "text/plain; charset=utf-8", extra={"Allow": "GET, HEAD"})

    do_POST = do_PUT = do_DELETE = do_PATCH = _refuse_write

    def _route(self, head: bool) -> None:
        url = urlsplit(self.path)
        ok, set_cookie = self.server_view.authorised(parse_qs(url.query), self.headers)
        if not ok:
            self._send(403, b"lvmd view: a token is needed (?token=...)\n", "text/plain; charset=utf-8")
            return
        extra = (
            {"Set-Cookie": f"{COOKIE}={self.server_view.token}; HttpOnly; SameSite=Strict; Path=/"}
            if set_cookie
            else {}
        )
        path = url.path
        if path in ("/", "/index.html"):
            self._file("index.html", head, extra)
        elif path.startswith("/static/"):
            self._file(path[len("/static/") :], head, extra)
        elif path == "/api/state":
            body = to_json(self.server_view.snapshot()).encode()
            self._send(200, body, "application/json", head=head, extra=extra)
        elif path == "/events":
            if head:
                self._send(200, b"", "text/event-stream", head=True)
            else:
                self._events()
        elif path == "/favicon.ico":
            self._send(204, b"", "image/x-icon", head=head)
        else:
            self._send(404, b"not found\n", "text/plain; charset=utf-8", head=head)

    def _file(self, name: str, head: bool, extra: dict[str, str]) -> None:
        body = self.server_view.files.get(name)  # only the package's own files: no path is opened
        if body is None:
            self._send(404, b"not found\n", "text/plain; charset=utf-8", head=head)
            return
        ctype = TYPES["." + name.rsplit(".", 1)[-1]]
        self._send(200, body, ctype, head=head, extra=extra)

    def _send(self, code: int, body: bytes, ctype: str, head: bool = False, extra: dict | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self._common_headers(extra)
        self.end_headers()
        if not head and body:
            self.wfile.write(body)

    def _common_headers(self, extra: dict | None) -> None:
        self.send_header("Content-Security-Policy", CSP)
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        self.send_header("Cache-Control", "no-store")
        for k, v in (extra or {}).items():
            self.send_header(k, v)

    def _events(self) -> None:
        client = self.server_view.add_client(self.address_string())
        if client is None:
            self._send(503, b"too many viewers\n", "text/plain; charset=utf-8")
            return
        try:
            self.connection.settimeout(WRITE_TIMEOUT_S)
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self._common_headers(None)
            self.send_header("Connection", "close")
            self.end_headers()
            self.close_connection = True
            self.wfile.write(f"retry: {RETRY_MS}\n\n".encode() + sse("state", self.server_view.snapshot()))
            self.wfile.flush()
            while True:
                try:
                    data = client.queue.get(timeout=KEEPALIVE_S)
                except queue.Empty:
                    data = b": keepalive\n\n"
                if data is None:
                    break
                self.wfile.write(data)
                self.wfile.flush()
                client.sent += 1
                with self.server_view.lock:
                    self.server_view.stats["bytes_sent"] += len(data)
        except OSError as e:  # gone, or too slow to take a frame in WRITE_TIMEOUT_S
            log.info("view: %s left (%s)", client.peer, type(e).__name__)
        finally:
            self.server_view.remove_client(client)


def _handler(server: ViewServer) -> type[ViewHandler]:
    return type("Handler", (ViewHandler,), {"server_view": server})
