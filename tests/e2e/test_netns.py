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

from tests.support import ROOT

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
    root = str(ROOT)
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


# --- the secured hall: TLS, users, access control, a late fusion node ---------------------------
VIEWER = """
import json, sys, time
sys.path.insert(0, {root!r})
from lvmd.bus import Bus
from lvmd.site import load_zenoh_file
bus = Bus("mscms1", load_zenoh_file({node!r}))
out = open({out!r}, "a", buffering=1)
def keep(k, p):
    out.write(json.dumps({{"t": time.time(), "k": k, "p": p.decode("utf-8", "replace")}}) + "\\n")
subs = [bus.subscribe(bus.keys.base + "/" + w, keep) for w in ("point/*", "obs/*", "obsbatch/*", "diag/**",
        "status/fusion", "truth/*")]
time.sleep({dur})
"""

INTRUDER = """
import json, sys, time
sys.path.insert(0, {root!r})
from lvmd.bus import Bus
from lvmd.site import load_zenoh_file
bus = Bus("mscms1", load_zenoh_file({node!r}))      # a valid observer's credentials
obs = {{"schema": "lvm.obs/1", "site": "mscms1", "sensor": "{sensor}", "target": "V1", "t_ns": time.time_ns(),
       "seq": 1, "kind": "distance", "d": 1.0, "cov": [[1e-6]], "raw": {{"forged": True}}}}
for i in range({n}):
    obs["t_ns"], obs["seq"] = time.time_ns(), i + 1
    bus.put(bus.keys.obs("{sensor}"), json.dumps(obs))
    time.sleep(0.02)
print("intruder: sent", {n}, flush=True)
bus.close()
"""

NO_ENTRY = """
import sys
sys.path.insert(0, {root!r})
from lvmd.bus import Bus
from lvmd.site import ZenohSettings
for name, s in [("plain tcp", ZenohSettings(mode="client", listen=[], connect=["tcp/{ip}:{port}"])),
                ("other CA", ZenohSettings(mode="client", listen=[], connect=["tls/{ip}:{port}"], tls={{"root_ca": {other_ca!r}}})),
                ("no password", ZenohSettings(mode="client", listen=[], connect=["tls/{ip}:{port}"], tls={{"root_ca": {ca!r}}}))]:
    try:
        Bus("mscms1", s).close()
        print(name, "CONNECTED", flush=True)
    except Exception as e:
        print(name, "refused:", str(e)[:80], flush=True)
"""


def _node_file(path, ip, port, user, pki):
    (path.parent / f"{user}.pw").write_text(f"{user}-secret\n")
    path.write_text(f'[zenoh]\nmode = "client"\nconnect = ["tls/{ip}:{port}"]\n'
                    f'tls = {{ root_ca = "{pki}/ca.pem" }}\nuser = "{user}"\n'
                    f'password_file = "{path.parent / (user + ".pw")}"\n')
    return str(path)


def _samples(path) -> list[dict]:
    """The subscriber's lines so far; the last one may still be being written (no newline yet)."""
    import json
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines(keepends=True) if line.endswith("\n")]


def _wait_for(what: str, cond, seconds: float) -> None:
    t_end = time.monotonic() + seconds
    while not cond():
        assert time.monotonic() < t_end, what + ": " + " | ".join(open(f).read()[-500:] for f in LOGS[-6:])
        time.sleep(0.5)


def test_secured_hall_tls_users_acl_and_a_late_fusion_node(namespaces, tmp_path):
    import json

    from lvmd.procs import stop_group
    from lvmd.security import make_certs
    ns, py, port = namespaces, sys.executable, 17447
    root = str(ROOT)
    lvmd = [py, "-m", "lvmd.cli"]
    pki = tmp_path / "pki"
    make_certs(str(pki), ["router"], extra_san=["IP:10.77.1.2", "IP:10.77.2.1"])
    make_certs(str(tmp_path / "other"), ["x"])                 # a CA the router's certificate is not from
    (tmp_path / "users.txt").write_text("".join(f"{u}:{u}-secret\n" for u in ("acq-1", "fus-1", "viewer", "sim-1")))
    (tmp_path / "roles.toml").write_text('acquire = ["acq-1"]\nfuse = ["fus-1"]\nobserve = ["viewer"]\nsim = ["sim-1"]\n')
    acq_node = _node_file(tmp_path / "acq.toml", "10.77.1.2", port, "acq-1", pki)
    fus_node = _node_file(tmp_path / "fus.toml", "10.77.2.1", port, "fus-1", pki)
    viewer_node = _node_file(tmp_path / "viewer.toml", "10.77.2.1", port, "viewer", pki)
    sim_node = _node_file(tmp_path / "sim.toml", "10.77.1.2", port, "sim-1", pki)
    router_cmd = [*lvmd, "router", "--listen", f"tls/0.0.0.0:{port}", "--tls", str(pki), "--users",
                  str(tmp_path / "users.txt"), "--acl", str(tmp_path / "roles.toml"), "--site", "mscms1"]
    fuse_cmd = [*lvmd, "-vv", "run", "--site-from-bus", "mscms1", "--role", "fuse", "--zenoh-config", fus_node]
    site, seen = tmp_path / "site.toml", tmp_path / "seen.jsonl"
    procs = []
    try:
        router = _in(ns["rtr"], *router_cmd)
        procs.append(router)
        procs.append(_in(ns["acq"], *lvmd, "sim", "--scenario", "mscms1", "--clean", "--site-out", str(site),
                         "--dir", str(tmp_path), "--zenoh", "tcp/127.0.0.1:9", "--zenoh-config", sim_node))
        _wait_for("simulator did not start", site.exists, 20)
        procs.append(_in(ns["acq"], *lvmd, "run", "--site", str(site), "--role", "acquire", "--zenoh-config", acq_node))
        procs.append(_in(ns["fus"], py, "-c", VIEWER.format(root=root, node=viewer_node, out=str(seen), dur=120)))
        _wait_for("no observations crossed the router",
                  lambda: sum("/obsbatch/" in s["k"] for s in _samples(seen)) > 20, 25)
        time.sleep(2.0)                  # the acquisition node's recent buffer fills
        fusion = _in(ns["fus"], *fuse_cmd)          # the fusion node starts late, with no site file
        fusion_log = LOGS[-1]
        procs.append(fusion)
        points = lambda: [s for s in _samples(seen) if "/point/" in s["k"]]  # noqa: E731
        _wait_for("no fused points", lambda: len(points()) >= 5, 30)
        assert "site mscms1 from lvm/@v1/mscms1/config" in open(fusion_log).read()
        warm = [int(line.split("warm-up: ")[1].split()[0]) for line in open(fusion_log) if "warm-up: " in line]
        # more than one per sensor (16): every reply, not zenoh's default latest-per-key consolidation
        assert warm and warm[0] > 16, f"the late fusion node got {warm} recent observations"

        # the operator's tools join with a viewer's credentials
        tools = [subprocess.run(["ip", "netns", "exec", ns["fus"], *lvmd, *args, "--zenoh-config", viewer_node],
                                capture_output=True, text=True, timeout=60)
                 for args in (["devices", "--site", "mscms1"], ["watch", "--site", "mscms1", "--last", "--duration", "0"])]
        assert tools[0].returncode == 0 and "cricket-A" in tools[0].stdout and "alive" in tools[0].stdout, tools[0]
        assert " mm " in tools[1].stdout or "no point" in tools[1].stdout, tools[1].stdout + tools[1].stderr

        # an authenticated observer cannot inject observations; nobody without credentials connects
        out = subprocess.run(["ip", "netns", "exec", ns["fus"], py, "-c",
                              INTRUDER.format(root=root, node=viewer_node, sensor="intruder-1", n=50)],
                             capture_output=True, text=True, timeout=60)
        assert "sent 50" in out.stdout, out.stderr[-800:]
        out = subprocess.run(["ip", "netns", "exec", ns["fus"], py, "-c", NO_ENTRY.format(
            root=root, ip="10.77.2.1", port=port, ca=str(pki / "ca.pem"), other_ca=str(tmp_path / "other/ca.pem"))],
            capture_output=True, text=True, timeout=120)
        lines = out.stdout.splitlines()
        assert len(lines) == 3 and all("refused" in x for x in lines), out.stdout + out.stderr[-800:]
        time.sleep(1.5)                  # a status/fusion sample after the intrusion
        got = _samples(seen)
        assert not any('"forged"' in s["p"] for s in got), "a forged observation was delivered"
        assert any("/truth/" in s["k"] for s in got), "the simulator's `sim` user could not publish truth"
        status = [json.loads(s["p"]) for s in got if s["k"].endswith("/status/fusion")]
        assert status and status[-1]["counters"].get("unknown_sensor", 0) == 0
        assert not any(k.startswith("intruder-1") for k in status[-1]["sequence"])

        # the router restarts: the flow resumes, and the observations lost meanwhile are reported
        stop_group(router)
        time.sleep(2.0)
        before = len(points())
        router = _in(ns["rtr"], *router_cmd)
        procs.append(router)
        _wait_for(f"points did not resume after the router restart ({before} before)",
                  lambda: len(points()) >= before + 5, 30)
        _wait_for("no seq_gap reported after the router restart",
                  lambda: any('"seq_gap"' in s["p"] for s in _samples(seen) if "/diag/fusion" in s["k"]), 10)

        # the fusion node restarts: it takes the site from the bus again and resumes
        stop_group(fusion)
        time.sleep(1.0)
        before = len(points())
        procs.append(_in(ns["fus"], *fuse_cmd))
        _wait_for("points did not resume after the fusion node restarted", lambda: len(points()) >= before + 5, 30)
    finally:
        for p in procs:
            stop_group(p)
