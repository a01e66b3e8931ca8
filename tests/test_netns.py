"""Issue 7 item 4 (first part): acquisition, router and fusion in three network namespaces joined by
veth links (root and iproute2 needed, as on CI): fused points cross two hops, and a router restart
resumes them without restarting the nodes. Traffic stays inside the namespaces."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import uuid

import pytest

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                                reason="needs root and iproute2 (ip netns)")

SUB = """
import json, sys, time
sys.path.insert(0, {root!r})
from lvmd.bus import Bus, client_settings
bus = Bus("mscms1", client_settings({ep!r}))
out = open({out!r}, "a", buffering=1)
bus.subscribe(bus.keys.point("*"), lambda k, p: out.write(str(time.time()) + "\\n"))
time.sleep({dur})
"""


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@pytest.fixture
def namespaces():
    tag = uuid.uuid4().hex[:6]
    ns = {k: f"lvmd-{k}-{tag}" for k in ("acq", "rtr", "fus")}
    for n in ns.values():
        _ip("netns", "add", n)
        _ip("-n", n, "link", "set", "lo", "up")
    links = (("acq", "rtr", "10.77.1.1", "10.77.1.2"), ("rtr", "fus", "10.77.2.1", "10.77.2.2"))
    for k, (a, b, ip_a, ip_b) in enumerate(links):
        va, vb = f"va{k}{tag}", f"vb{k}{tag}"
        _ip("link", "add", va, "type", "veth", "peer", "name", vb)
        _ip("link", "set", va, "netns", ns[a])
        _ip("link", "set", vb, "netns", ns[b])
        _ip("-n", ns[a], "addr", "add", f"{ip_a}/24", "dev", va)
        _ip("-n", ns[b], "addr", "add", f"{ip_b}/24", "dev", vb)
        _ip("-n", ns[a], "link", "set", va, "up")
        _ip("-n", ns[b], "link", "set", vb, "up")
    yield ns
    for n in ns.values():
        subprocess.run(["ip", "netns", "del", n], capture_output=True)


LOGS = []


def _in(ns: str, *cmd: str) -> subprocess.Popen:
    log = open(os.path.join(os.environ.get("LVMD_NETNS_LOGS", "/tmp"), f"netns-{len(LOGS)}.log"), "w")
    LOGS.append(log.name)
    return subprocess.Popen(["ip", "netns", "exec", ns, *cmd], stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)


def _count(path) -> int:
    return len(path.read_text().splitlines()) if path.exists() else 0


def test_points_cross_two_hops_and_survive_a_router_restart(namespaces, tmp_path):
    from lvmd.procs import stop_group
    ns = namespaces
    py = sys.executable
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    port = 17447
    lvmd = [py, "-m", "lvmd.cli"]
    site = tmp_path / "site.toml"
    procs = []
    try:
        router = _in(ns["rtr"], *lvmd, "router", "--listen", f"tcp/0.0.0.0:{port}")
        procs.append(router)
        sim = _in(ns["acq"], *lvmd, "sim", "--scenario", "mscms1", "--clean", "--site-out", str(site), "--dir",
                  str(tmp_path), "--zenoh", f"tcp/10.77.1.2:{port}")
        procs.append(sim)
        t_end = time.monotonic() + 20
        while not site.exists():
            assert time.monotonic() < t_end, "simulator did not start"
            time.sleep(0.2)
        procs.append(_in(ns["acq"], *lvmd, "run", "--site", str(site), "--role", "acquire",
                         "--connect", f"tcp/10.77.1.2:{port}"))
        procs.append(_in(ns["fus"], *lvmd, "run", "--site", str(site), "--role", "fuse",
                         "--connect", f"tcp/10.77.2.1:{port}"))
        out = tmp_path / "points.txt"
        procs.append(_in(ns["fus"], py, "-c", SUB.format(root=root, ep=f"tcp/10.77.2.1:{port}", out=str(out), dur=40)))
        t_end = time.monotonic() + 20
        while _count(out) < 5:
            assert time.monotonic() < t_end, "no fused points crossed the router: " + " | ".join(
                open(f).read()[-600:] for f in LOGS)
            time.sleep(0.5)
        stop_group(router)
        time.sleep(2.0)
        before = _count(out)
        router = _in(ns["rtr"], *lvmd, "router", "--listen", f"tcp/0.0.0.0:{port}")
        procs.append(router)
        t_end = time.monotonic() + 25
        while _count(out) < before + 5:
            assert time.monotonic() < t_end, f"points did not resume after the router restart ({before} before)"
            time.sleep(0.5)
    finally:
        for p in procs:
            stop_group(p)
