"""lvmd view's HTTP side (issue 14): the page and its assets from its own origin, the JSON snapshot,
the event stream, a slow client dropped, read-only, the token beyond loopback. An HTTP client, no
browser (tests/e2e/test_view_browser.py has the browser)."""

from __future__ import annotations

import http.client
import json
import time

import pytest

from lvmd.errors import UsageError
from lvmd.siteload import load_site
from lvmd.view import server as server_mod
from lvmd.view.server import QUEUE_FRAMES, ViewServer, static_files
from lvmd.view.service import choose_token, parse_listen
from lvmd.view.state import ViewState
from tests.support import GOLDEN
from tests.unit.view.test_view_state import point


@pytest.fixture
def view():
    st = ViewState("workshop")
    st.set_site(load_site(GOLDEN / "workshop" / "site.toml"))
    srv = ViewServer(st, "127.0.0.1", 0, rate_hz=50.0)
    srv.start()
    yield st, srv
    srv.stop()


def get(srv, path, headers=None, method="GET"):
    c = http.client.HTTPConnection(*srv.address, timeout=5)
    c.request(method, path, headers=headers or {})
    r = c.getresponse()
    body = r.read()
    c.close()
    return r, body


def test_page_and_assets_from_its_own_origin(view):
    _, srv = view
    r, body = get(srv, "/")
    assert r.status == 200 and r.getheader("Content-Type").startswith("text/html")
    csp = r.getheader("Content-Security-Policy")
    assert "default-src 'none'" in csp and "connect-src 'self'" in csp and "script-src 'self'" in csp
    html = body.decode()
    assert "http://" not in html and "https://" not in html  # nothing from elsewhere
    for name in ("app.js", "scene.js", "plots.js", "style.css"):
        r, body = get(srv, f"/static/{name}")
        assert r.status == 200 and body == static_files()[name]
        assert b"https://" not in body and b"http://" not in body
    assert get(srv, "/static/../server.py")[0].status == 404
    assert get(srv, "/static/nothing.js")[0].status == 404
    assert get(srv, "/favicon.ico")[0].status == 204


def test_page_weight_stays_small():
    weight = sum(len(b) for b in static_files().values())
    assert 10_000 < weight < 100_000, weight  # written here, no bundle: about 40 kB (docs/view.md)


def test_read_only(view):
    _, srv = view
    for method in ("POST", "PUT", "DELETE"):
        r, _ = get(srv, "/api/state", method=method)
        assert r.status == 405 and r.getheader("Allow") == "GET, HEAD"


def test_api_state_is_the_snapshot(view):
    st, srv = view
    st.on_points([point(target="V")])
    r, body = get(srv, "/api/state")
    snap = json.loads(body)
    assert r.status == 200 and snap["type"] == "state" and snap["site"] == "workshop"
    assert len(snap["scene"]["sensors"]) == 34 and snap["points"]["V"]["x_mm"] == [1000.0, 2000.0, 500.0]
    assert snap["server"]["clients"] == 0 and snap["settings"] == {}


def read_events(resp, n, timeout=5.0):
    """The first n events (event name, data) of an SSE response."""
    out, event, t_end = [], None, time.monotonic() + timeout
    while len(out) < n and time.monotonic() < t_end:
        line = resp.fp.readline().decode()
        if line.startswith("event: "):
            event = line[7:].strip()
        elif line.startswith("data: "):
            out.append((event, json.loads(line[6:])))
    return out


def test_event_stream_snapshot_then_frames(view):
    st, srv = view
    c = http.client.HTTPConnection(*srv.address, timeout=5)
    c.request("GET", "/events")
    r = c.getresponse()
    assert r.status == 200 and r.getheader("Content-Type") == "text/event-stream"
    (name, first), = read_events(r, 1)
    assert name == "state" and first["scene"] is not None
    st.on_points([point(target="A", x=(1.0, 0.0, 0.0))])
    st.on_points([point(target="A", x=(2.0, 0.0, 0.0))])
    frames = [f for e, f in read_events(r, 5) if e == "frame" and f["points"]]
    assert frames and frames[0]["points"]["A"]["x"] == [2.0, 0.0, 0.0]  # decimated: the newest
    assert srv.server_stats()["clients"] == 1
    c.close()


def test_a_client_that_does_not_read_is_dropped_not_buffered(view):
    _, srv = view
    slow = srv.add_client("slow")
    for i in range(QUEUE_FRAMES + 5):
        srv.broadcast("frame", {"i": i})
    assert slow.dropped and srv.server_stats()["dropped_slow"] == 1
    assert slow not in srv.clients and slow.queue.qsize() == 1  # only the end-of-stream sentinel


def test_too_many_viewers_are_refused(view, monkeypatch):
    _, srv = view
    monkeypatch.setattr(server_mod, "MAX_CLIENTS", 1)
    assert srv.add_client("one") is not None
    assert srv.add_client("two") is None and srv.server_stats()["refused"] == 1


def test_token_from_query_cookie_or_header():
    st = ViewState("s")
    srv = ViewServer(st, "127.0.0.1", 0, token="s3cret")
    srv.start()
    try:
        assert get(srv, "/")[0].status == 403
        assert get(srv, "/api/state?token=wrong")[0].status == 403
        assert get(srv, "/api/state?token=%C3%A9t%C3%A9")[0].status == 403  # non-ASCII: refused, not a crash
        r, _ = get(srv, "/?token=s3cret")
        assert r.status == 200
        cookie = r.getheader("Set-Cookie")
        assert cookie.startswith("lvmd_view_token=s3cret") and "HttpOnly" in cookie
        assert get(srv, "/static/app.js", {"Cookie": "lvmd_view_token=s3cret"})[0].status == 200
        assert get(srv, "/api/state", {"Authorization": "Bearer s3cret"})[0].status == 200
        assert srv.url.endswith("?token=s3cret")
    finally:
        srv.stop()


def test_binding_beyond_loopback_needs_a_flag_and_a_token():
    with pytest.raises(ValueError, match="needs a token"):
        ViewServer(ViewState("s"), "0.0.0.0", 0)
    with pytest.raises(UsageError, match="--allow-remote"):
        choose_token("0.0.0.0", False, None)
    assert len(choose_token("0.0.0.0", True, None)) >= 20  # random, printed with the URL
    assert choose_token("0.0.0.0", True, "mine") == "mine"
    assert choose_token("127.0.0.1", False, None) is None
    assert parse_listen("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert parse_listen("[::1]:0") == ("::1", 0)
    with pytest.raises(UsageError):
        parse_listen("8080")


def test_a_stuck_browser_over_tcp_is_dropped(view, monkeypatch):
    """A viewer that connects and never reads: its socket fills, then its queue; it is dropped and
    the frames to it are not kept."""
    import socket

    _, srv = view
    monkeypatch.setattr(server_mod, "WRITE_TIMEOUT_S", 0.5)
    s = socket.create_connection(srv.address)
    s.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")
    t_end = time.monotonic() + 5
    while srv.server_stats()["clients"] == 0 and time.monotonic() < t_end:
        time.sleep(0.01)
    assert srv.server_stats()["clients"] == 1
    big = {"pad": "x" * 200_000}
    t_end = time.monotonic() + 20
    while srv.server_stats()["clients"] and time.monotonic() < t_end:
        srv.broadcast("frame", big)
        time.sleep(0.005)
    assert srv.server_stats()["clients"] == 0  # dropped, not buffered
    s.close()


def test_a_nan_from_the_bus_does_not_stop_the_frames(view):
    """Python's json reads NaN; the browser's JSON.parse does not: the view sends null instead."""
    st, srv = view
    st.on_points([{**point(target="A"), "chi2": float("nan"), "s0": float("inf")}])
    r, body = get(srv, "/api/state")
    snap = json.loads(body, parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    assert snap["points"]["A"]["chi2"] is None and snap["points"]["A"]["s0"] is None
    c = http.client.HTTPConnection(*srv.address, timeout=5)
    c.request("GET", "/events")
    resp = c.getresponse()
    st.on_points([{**point(target="B"), "chi2": float("nan")}])
    frames = [f for e, f in read_events(resp, 6) if e == "frame" and "B" in f["points"]]
    assert frames and frames[0]["points"]["B"]["chi2"] is None
    c.close()
