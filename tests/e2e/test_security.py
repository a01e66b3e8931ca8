"""Scale-out security (issue 7 item 2, first part): a `lvmd router` process with zenoh's own
user/password authentication, a default-deny access control built from lvmd's roles, and TLS.
Loopback only here; the network-namespace topology is not built yet."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from lvmd.bus import Bus
from lvmd.procs import stop_group
from lvmd.site import ZenohSettings
from tests.support.procs import free_port, start_lvmd


def _wait_listening(port: int, proc, seconds: float = 15.0) -> None:
    import socket
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        assert proc.poll() is None, proc.stdout.read()
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError("router not listening")


def _bus(tmp_path, ep, user=None, password=None, tls=None):
    pw = None
    if user:
        pw = tmp_path / f"{user}-{password}.pw"
        pw.write_text(password + "\n")
    return Bus("hall", ZenohSettings(mode="client", listen=[], connect=[ep], user=user,
                                     password_file=str(pw) if pw else None, tls=tls or {}))


@pytest.fixture
def secured_router(tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    (tmp_path / "users.txt").write_text("acq-1:a-secret\nfus-1:f-secret\nviewer:v-secret\n")
    (tmp_path / "roles.toml").write_text('acquire = ["acq-1"]\nfuse = ["fus-1"]\nobserve = ["viewer"]\n')
    proc = start_lvmd("router", "--listen", ep, "--users", str(tmp_path / "users.txt"),
                      "--roles", str(tmp_path / "roles.toml"), "--site", "hall")
    _wait_listening(port, proc)
    yield ep
    stop_group(proc)


def test_only_acquisition_nodes_publish_observations_and_only_fusion_publishes_points(tmp_path, secured_router):
    _check_roles(tmp_path, secured_router)


def _check_roles(tmp_path, ep):
    got = {"obs": [], "point": [], "obsnode": []}
    viewer = _bus(tmp_path, ep, "viewer", "v-secret")
    subs = [viewer.subscribe(viewer.keys.obs("*"), lambda k, p: got["obs"].append(p)),
            viewer.subscribe(viewer.keys.obsnode("*"), lambda k, p: got["obsnode"].append(p)),
            viewer.subscribe(viewer.keys.point("*"), lambda k, p: got["point"].append(p))]
    acq = _bus(tmp_path, ep, "acq-1", "a-secret")
    fus = _bus(tmp_path, ep, "fus-1", "f-secret")
    intruder = _bus(tmp_path, ep, "viewer", "v-secret")       # authenticated, but not an acquisition node
    time.sleep(1.0)
    for _ in range(3):
        acq.put(acq.keys.obs("us-01"), b'{"from": "acq"}')
        intruder.put(intruder.keys.obs("us-01"), b'{"from": "intruder"}')
        acq.put(acq.keys.obsnode("host-1"), b"LVMN acq")  # lvm.obsnode/1: the same role as obs
        intruder.put(intruder.keys.obsnode("host-1"), b"LVMN intruder")
        fus.put(fus.keys.point("A"), b'{"from": "fus"}')
        acq.put(acq.keys.point("A"), b'{"from": "acq"}')
        time.sleep(0.3)
    time.sleep(0.5)
    for s in subs:
        s.undeclare()
    for b in (viewer, acq, fus, intruder):
        b.close()
    assert got["obs"] and all(p == b'{"from": "acq"}' for p in got["obs"])
    assert got["obsnode"] and all(p == b"LVMN acq" for p in got["obsnode"])
    assert got["point"] and all(p == b'{"from": "fus"}' for p in got["point"])


def test_a_wrong_password_cannot_connect(tmp_path, secured_router):
    with pytest.raises(Exception, match="connect"):
        _bus(tmp_path, secured_router, "acq-1", "guess")
    with pytest.raises(Exception, match="connect"):
        _bus(tmp_path, secured_router)                        # no credentials at all


def test_tls_links_need_the_sites_ca(tmp_path):
    r = subprocess.run([sys.executable, "-m", "lvmd.cli", "certs", "--out", str(tmp_path / "pki"),
                        "--names", "router,client"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    port = free_port()
    ep = f"tls/localhost:{port}"
    proc = start_lvmd("router", "--listen", ep, "--tls", str(tmp_path / "pki"))
    try:
        _wait_listening(port, proc)
        got = []
        ok = _bus(tmp_path, ep, tls={"root_ca": str(tmp_path / "pki" / "ca.pem")})
        ok2 = _bus(tmp_path, ep, tls={"root_ca": str(tmp_path / "pki" / "ca.pem")})
        sub = ok.subscribe(ok.keys.obs("*"), lambda k, p: got.append(p))
        time.sleep(0.5)
        ok2.put(ok2.keys.obs("s"), b"over tls")
        time.sleep(0.5)
        sub.undeclare()
        ok.close()
        ok2.close()
        assert got == [b"over tls"]
        # another CA: the router's certificate does not verify
        r2 = subprocess.run([sys.executable, "-m", "lvmd.cli", "certs", "--out", str(tmp_path / "other"),
                             "--names", "x"], capture_output=True, text=True, timeout=60)
        assert r2.returncode == 0
        with pytest.raises(Exception, match="connect"):
            _bus(tmp_path, ep, tls={"root_ca": str(tmp_path / "other" / "ca.pem")})
        with pytest.raises(Exception, match="connect"):
            _bus(tmp_path, f"tcp/127.0.0.1:{port}")          # plain TCP to a TLS port
    finally:
        stop_group(proc)


def test_mtls_needs_a_client_certificate_from_the_sites_ca(tmp_path):
    from lvmd.security import make_certs
    pki = tmp_path / "pki"
    made = make_certs(str(pki), ["router", "acq-1"])
    other = make_certs(str(tmp_path / "other"), ["acq-1"])       # same name, another CA
    port = free_port()
    ep = f"tls/localhost:{port}"
    proc = start_lvmd("router", "--listen", ep, "--tls", str(pki), "--mtls")
    try:
        _wait_listening(port, proc)
        ca = str(pki / "ca.pem")
        good = _bus(tmp_path, ep, tls={"root_ca": ca, "certificate": made["acq-1"]["certificate"],
                                       "private_key": made["acq-1"]["private_key"], "mtls": True})
        good.close()
        for tls in ({"root_ca": ca},                              # no client certificate
                    {"root_ca": ca, "certificate": other["acq-1"]["certificate"],
                     "private_key": other["acq-1"]["private_key"], "mtls": True}):
            with pytest.raises(Exception, match="connect"):
                _bus(tmp_path, ep, tls=tls)
    finally:
        stop_group(proc)


def test_fusion_nodes_partition_the_targets_and_acquisition_nodes_the_devices():
    from lvmd.daemon import Daemon
    from lvmd.fusion_loop import FusionLoop
    from lvmd.site import parse_site
    from sims.cricket import mscms1_world, site_document
    world = mscms1_world(seed=1)
    doc = site_document(world, {"cricket-A": "/dev/null", "cricket-B": "/dev/null"}, endpoint="tcp/127.0.0.1:1")
    site = parse_site(doc)

    class _NoBus:
        keys = None
    loop = FusionLoop(site, _NoBus(), targets={"V"})                 # a probe tip: A and B come along
    assert loop.targets == {"A", "B", "V"}
    one = Daemon(site, role="acquire", bus=object(), devices={"cricket-A"})
    assert [s.device.id for s in one.supervisors] == ["cricket-A"] and one.fusion is None
    with pytest.raises(ValueError, match="ghost"):
        Daemon(site, role="acquire", bus=object(), devices={"ghost"})


def test_the_printed_config_runs_the_same_router_as_zenohd_would(tmp_path):
    """`lvmd router --print-config` is a complete zenoh configuration: loaded by zenoh's own
    Config.from_file (what `zenohd -c FILE` does) it enforces the same users and roles. Here with
    the access control given as zenoh's JSON5 block (with a comment) through --acl."""
    import json

    from lvmd.security import acl_config, load_roles
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    (tmp_path / "users.txt").write_text("acq-1:a-secret\nfus-1:f-secret\nviewer:v-secret\n")
    (tmp_path / "roles.toml").write_text('acquire = ["acq-1"]\nfuse = ["fus-1"]\nobserve = ["viewer"]\n')
    block = json.dumps(acl_config(load_roles(str(tmp_path / "roles.toml")), "hall"), indent=1)
    (tmp_path / "acl.json5").write_text("// written by hand, JSON5\n" + block)
    out = subprocess.run([sys.executable, "-m", "lvmd.cli", "router", "--listen", ep, "--users",
                          str(tmp_path / "users.txt"), "--acl", str(tmp_path / "acl.json5"), "--print-config"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    (tmp_path / "zenohd.json5").write_text(out.stdout)
    proc = subprocess.Popen([sys.executable, "-c", "import sys, time, zenoh; "
                             "s = zenoh.open(zenoh.Config.from_file(sys.argv[1])); time.sleep(60)",
                             str(tmp_path / "zenohd.json5")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    try:
        _wait_listening(port, proc)
        _check_roles(tmp_path, ep)
        with pytest.raises(Exception, match="connect"):
            _bus(tmp_path, ep, "acq-1", "guess")
    finally:
        stop_group(proc)


def test_router_refuses_a_bad_acl_file(tmp_path):
    (tmp_path / "acl.json5").write_text("{ rules: [ }")
    out = subprocess.run([sys.executable, "-m", "lvmd.cli", "router", "--listen", "tcp/127.0.0.1:1", "--users",
                          str(tmp_path / "acl.json5"), "--acl", str(tmp_path / "acl.json5"), "--print-config"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "not a zenoh access_control block" in out.stderr


def test_a_node_started_before_its_router_joins_when_the_router_comes_up(tmp_path):
    """Nodes may start in any order: a client whose router is not there yet retries every second."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    (tmp_path / "site.toml").write_text(
        '[site]\nname = "hall"\n[[sensor]]\nid = "s1"\nsystem = "s1"\nkind = "distance"\n'
        'position = [0.0, 0.0, 3.0]\nsigma = { d = 0.01 }\n')
    node = start_lvmd("run", "--site", str(tmp_path / "site.toml"), "--role", "fuse", "--connect", ep)
    router = None
    try:
        time.sleep(3.0)
        assert node.poll() is None, node.stdout.read()
        router = start_lvmd("router", "--listen", ep)
        _wait_listening(port, router)
        bus = Bus("hall", ZenohSettings(mode="client", listen=[], connect=[ep]))
        try:
            t_end, docs = time.monotonic() + 15, []
            while not docs and time.monotonic() < t_end:
                docs = bus.get_json(bus.keys.config, timeout_s=1.0)
        finally:
            bus.close()
        assert docs and docs[0]["site"]["name"] == "hall"
    finally:
        stop_group(node)
        if router is not None:
            stop_group(router)
    assert "retrying every 1 s" in node.stdout.read()
