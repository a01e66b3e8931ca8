"""The connection loop every driver shares (drivers.base.Driver.run): a device lost after a session
that ran is reconnected at once; one that drops every connection at once waits between attempts."""

from __future__ import annotations

import threading
import time

from drivers.base import Driver
from drivers.emscon import EmsconDriver
from lvmd.site import parse_site
from sims.geocom import site_document
from tests.support.emscon_site import as_emscon
from tests.support.links import RecordingLink


class _Flaky(Driver):
    """Opens at once; each session lasts `session_s`, then the device is lost."""

    declared_options = EmsconDriver.declared_options
    retry_interval_s = 0.3
    reconnect_at_once_after_s = 0.05

    def __init__(self, device, site, link, session_s: float) -> None:
        super().__init__(device, site, link)
        self.session_s = session_s
        self.opens: list[float] = []
        self.ends: list[float] = []

    def open(self):
        self.opens.append(time.monotonic())
        return self

    def close(self, handle) -> None:
        pass

    def session(self, handle, stop: threading.Event) -> str:
        stop.wait(self.session_s)
        self.ends.append(time.monotonic())
        raise OSError("link reset")


def _gaps(session_s: float) -> list[float]:
    doc = site_document("socket://127.0.0.1:1", "tcp/127.0.0.1:1")
    as_emscon(doc)
    site = parse_site(doc)
    drv = _Flaky(site.devices["geocom-1"], site, RecordingLink(), session_s)
    stop = threading.Event()
    th = threading.Thread(target=drv.run, args=(stop,))
    th.start()
    time.sleep(1.0)
    stop.set()
    th.join(2)
    return [o - e for e, o in zip(drv.ends, drv.opens[1:], strict=False)]


def test_a_device_lost_after_a_session_that_ran_is_reopened_at_once():
    gaps = _gaps(0.1)                      # sessions of 0.1 s > reconnect_at_once_after_s
    assert len(gaps) >= 4 and max(gaps) < 0.05, gaps


def test_a_device_that_drops_every_connection_at_once_is_not_reopened_in_a_tight_loop():
    gaps = _gaps(0.0)
    assert 1 <= len(gaps) <= 4 and min(gaps) >= 0.3, gaps
