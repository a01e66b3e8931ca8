"""`lvmd view`'s pieces joined: a ViewState fed from the bus (ViewFeeds) and served (ViewServer).
Used by the verb and by `lvmd demo`."""

from __future__ import annotations

import logging
import secrets
from dataclasses import dataclass

from lvmd.errors import UsageError
from lvmd.view.feeds import ViewFeeds
from lvmd.view.server import ViewServer, is_loopback
from lvmd.view.state import ViewState

log = logging.getLogger("lvmd.view")

DEFAULT_LISTEN = "127.0.0.1:8080"


def parse_listen(text: str, flag: str = "--listen") -> tuple[str, int]:
    """HOST:PORT (an IPv6 host in brackets: [::1]:8080); port 0 takes a free one."""
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or int(port) > 65535:
        raise UsageError(f"{flag} {text!r}: expected HOST:PORT, e.g. {DEFAULT_LISTEN}")
    host = host.strip("[]") or "127.0.0.1"
    return host, int(port)


def choose_token(host: str, allow_remote: bool, token: str | None, flag: str = "--listen") -> str | None:
    """No token on loopback unless given; elsewhere only with --allow-remote, and then always one
    (a random one when none is given: it is printed in the URL)."""
    if is_loopback(host):
        return token
    if not allow_remote:
        raise UsageError(
            f"{flag} {host}: not a loopback address; the view is served beyond this host only by "
            "`lvmd view --allow-remote` (with a token: --token-file FILE, or a random one printed with the URL)"
        )
    return token or secrets.token_urlsafe(18)


@dataclass
class View:
    state: ViewState
    server: ViewServer
    feeds: ViewFeeds | None = None

    def follow(self, bus, site: str) -> None:
        """Subscribe to `site`'s keys on `bus` (once its name is known)."""
        self.state.site_name = site
        self.feeds = ViewFeeds(bus, site, self.state)

    def close(self) -> None:
        self.server.stop()
        if self.feeds is not None:
            self.feeds.close()


def serve_view(host: str, port: int, token: str | None, rate_hz: float, k: float) -> View:
    """The page served on host:port (started) from a state that waits for a site (`View.follow`):
    a browser opened before the site is up is told what it waits for, not refused."""
    state = ViewState(None)
    try:
        server = ViewServer(state, host, port, token=token, rate_hz=rate_hz, settings={"k": k})
    except OSError as e:
        raise UsageError(f"lvmd view: cannot listen on {host}:{port}: {e.strerror or e}") from None
    server.start()
    log.info("view: serving %s (frames at most %g Hz)", server.url, rate_hz)
    return View(state, server)
