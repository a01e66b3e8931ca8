"""`lvmd view` in a real browser (issue 14): Debian's chromium, headless, driven by playwright
(pointed at /usr/bin/chromium: no browser is downloaded), against `lvmd sim`, `lvmd run` and
`lvmd view` as separate processes on free loopback ports.

Checked: the device rows appear; as many sensors and ellipsoids are drawn as the site has sensors
(with a pose) and points; an unplugged device turns stale or lost within 2 s; a rejected epoch turns
the verdict red; the page reconnects after `lvmd view` restarts; without WebGL it says so and draws a
2D projection; the phone layout is one column; no request leaves 127.0.0.1; no console error but
the refused reconnections while the view is down; a live calibration's progress is shown. A screenshot is saved (LVMD_TEST_ARTEFACTS, default
build/test-artefacts/)."""

from __future__ import annotations

import os
import shutil
import socket
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

import pytest

from lvmd.bus import Bus, client_settings
from lvmd.procs import free_port, stop_group
from lvmd.siteload import load_site
from tests.support import ROOT
from tests.support.procs import start_lvmd

pytestmark = pytest.mark.e2e

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
         "--disable-quic"]
UNPLUG_AT, UNPLUG_FOR = 14.0, 5.0
ARTEFACTS = Path(os.environ.get("LVMD_TEST_ARTEFACTS", ROOT / "build" / "test-artefacts"))


def _browser_or_skip():
    if not os.path.exists(CHROMIUM):
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} is missing: .ci/run installs Debian's chromium")
        pytest.skip("no chromium here (apt-get install chromium)")
    return pytest.importorskip("playwright.sync_api")


def listening(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
        return True
    except OSError:
        return False


def wait_for(fn, timeout, what, step=0.05):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = fn()
        if v:
            return v
        time.sleep(step)
    raise AssertionError(f"not within {timeout} s: {what}")


@pytest.fixture(scope="module")
def site_processes(tmp_path_factory):
    d = tmp_path_factory.mktemp("view")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    http_port = free_port()
    site_file = d / "site.toml"
    procs = []
    try:
        procs.append(start_lvmd("sim", "--scenario", "mscms1", "--site-out", str(site_file), "--dir", str(d),
                                "--zenoh", endpoint, "--seed", "5", "--unplug", f"cricket-A:{UNPLUG_AT}:{UNPLUG_FOR}"))
        wait_for(site_file.exists, 20, "the simulator's site file")
        procs.append(start_lvmd("run", "--site", str(site_file)))
        view_args = ("view", "--connect", endpoint, "--listen", f"127.0.0.1:{http_port}", "--rate-hz", "20")
        procs.append(start_lvmd(*view_args))
        wait_for(lambda: listening(http_port), 20, "lvmd view listening")
        yield {"site": load_site(site_file), "endpoint": endpoint, "url": f"http://127.0.0.1:{http_port}/",
               "procs": procs, "view_args": view_args}
    finally:
        for p in procs:
            stop_group(p, 10.0)


def test_the_page_in_chromium(site_processes):
    sync_api = _browser_or_skip()
    site, url = site_processes["site"], site_processes["url"]
    unplugged: list[float] = []
    bus = Bus(site.name, client_settings(site_processes["endpoint"]))
    bus.subscribe(bus.keys.diag("sim"), lambda k, p: unplugged.append(time.monotonic()) if b"unplugged" in p else None)
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            _check_page(browser, site, url, site_processes, unplugged, bus)
            _check_without_webgl(browser, site, url)
            _check_phone(browser, url)
        finally:
            browser.close()
            bus.close()


def _check_page(browser, site, url, procs, unplugged, bus):
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    errors, hosts, outage = [], set(), threading.Event()
    page.on("console", lambda m: errors.append((outage.is_set(), m.text)) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append((False, str(e))))
    page.on("request", lambda r: hosts.add(urlsplit(r.url).hostname) if not r.url.startswith("data:") else None)
    page.goto(url)
    js = page.evaluate

    # the device rows appear, and the scene draws what the site has
    wait_for(lambda: js("document.querySelectorAll('#devices tbody tr[data-device]').length") >= len(site.devices),
             20, "device rows")
    rows = set(js("[...document.querySelectorAll('#devices tbody tr')].map(r => r.dataset.device)"))
    assert set(site.devices) <= rows
    with_pose = sum(1 for s in site.sensors.values() if s.kind != "tilt")
    wait_for(lambda: js("lvmdView.counts.sensors") == with_pose, 10, f"{with_pose} sensors drawn")
    wait_for(lambda: js("lvmdView.sensorStates.connected") == with_pose, 10, "every sensor coloured connected")
    wait_for(lambda: js("lvmdView.counts.ellipsoids") == 3, 20, "ellipsoids of A, B and the tip V")
    assert js("lvmdView.counts.ellipsoids") == js("Object.values(lvmdView.model.points).filter(p => p.axes).length")
    assert js("lvmdView.webgl") is True

    # an unplugged device turns stale or lost within 2 s of the simulator pulling it
    wait_for(lambda: unplugged, UNPLUG_AT + 25, "the simulator's unplug")
    t_gone = wait_for(lambda: time.monotonic() if js("lvmdView.deviceState('cricket-A')") in ("stale", "lost")
                      else None, 5, "cricket-A stale or lost")
    shown = js("lvmdView.deviceState('cricket-A')")
    print(f"cricket-A shown {shown} {t_gone - unplugged[0]:.2f} s after the unplug")
    assert t_gone - unplugged[0] <= 2.0
    wait_for(lambda: js("lvmdView.deviceState('cricket-A')") == "connected", UNPLUG_FOR + 15, "cricket-A back")

    # a rejected epoch turns the verdict red (the simulator's reflections make some: not --clean)
    wait_for(lambda: js("lvmdView.verdict()") == "rejected", 60, "a rejected epoch of the tip")
    colour = js("getComputedStyle(document.getElementById('verdict')).backgroundColor")
    assert js("document.getElementById('verdict').className") == "verdict verdict-rejected"
    assert colour == "rgb(239, 78, 78)", colour
    ARTEFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTEFACTS / "view.png"))

    # a live calibration's progress (lvm.calibprogress/1, as `lvmd calibrate --live` publishes it)
    assert js("document.getElementById('calib-panel').hidden") is True
    bus.put_json(bus.keys.calibration, {
        "schema": "lvm.calibprogress/1", "site": site.name, "t_ns": time.time_ns(), "method": "network",
        "stations_total": 12, "stations_done": 5, "current": {"id": "s6", "body": "probe", "seconds_left": 4.0},
        "m_per_dof": {"us-01": 2.5, "us-02": 1.0}, "threshold": 2.0, "undetermined": ["us-02"], "s0": 1.04,
        "observations": 812})
    wait_for(lambda: not js("document.getElementById('calib-panel').hidden"), 5, "the calibration panel")
    summary = js("document.getElementById('calib-summary').textContent")
    assert "5/12 station(s)" in summary and "s0 = 1.040" in summary and "undetermined: us-02" in summary, summary
    assert js("document.querySelectorAll('#calib-sensors tbody tr').length") == 2

    # the page reconnects after `lvmd view` restarts
    view_proc = procs["procs"][2]
    outage.set()
    stop_group(view_proc, 10.0)
    wait_for(lambda: js("lvmdView.connected") is False, 10, "the page noticing the view went")
    assert "reconnecting" in js("document.getElementById('conn').textContent")
    procs["procs"][2] = start_lvmd(*procs["view_args"])
    wait_for(lambda: js("lvmdView.states") >= 2 and js("lvmdView.connected"), 30, "the page reconnected")
    outage.clear()
    wait_for(lambda: js("lvmdView.frames") > 0 and js("lvmdView.counts.sensors") == with_pose, 10, "drawn again")
    time.sleep(1.0)

    assert hosts == {"127.0.0.1"}, hosts  # no request left the host
    bad = [text for during_outage, text in errors if not (during_outage and "ERR_CONNECTION_REFUSED" in text)]
    assert not bad, bad
    assert js("lvmdView.errors") == []
    page.close()


def _check_without_webgl(browser, site, url):
    page = browser.new_page(viewport={"width": 1200, "height": 800})
    page.add_init_script("""const get = HTMLCanvasElement.prototype.getContext;
        HTMLCanvasElement.prototype.getContext = function (kind, ...rest) {
          return kind.includes('webgl') ? null : get.call(this, kind, ...rest); };""")
    page.goto(url)
    with_pose = sum(1 for s in site.sensors.values() if s.kind != "tilt")
    wait_for(lambda: page.evaluate("lvmdView.counts.sensors") == with_pose, 15, "sensors drawn in 2D")
    assert page.evaluate("lvmdView.webgl") is False
    assert "2D projection" in page.evaluate("document.getElementById('legend').textContent")
    page.close()


def _check_phone(browser, url):
    page = browser.new_page(viewport={"width": 390, "height": 844}, device_scale_factor=2, is_mobile=True)
    page.goto(url)
    wait_for(lambda: page.evaluate("lvmdView.states") >= 1, 15, "the page on a phone")
    tip, scene = page.locator("#tip-panel").bounding_box(), page.locator("#scene-panel").bounding_box()
    assert tip["y"] < scene["y"] and abs(tip["x"] - scene["x"]) < 1  # one column, the numbers first
    assert page.evaluate("document.documentElement.scrollWidth") <= 390  # nothing off the side
    ARTEFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTEFACTS / "view-phone.png"), full_page=True)
    page.close()
