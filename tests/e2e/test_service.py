"""Operating for real (issue 7 item 5): journald's native protocol with structured fields, the
systemd notifications and watchdog, SIGTERM closing recordings whole, the unit files and udev rules
as installed, and the daemon running as an unprivileged user."""

from __future__ import annotations

import gzip
import json
import logging
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from lvmd.service import JournalHandler, notify
from tests.support import ROOT


def parse_journal_entry(data: bytes) -> dict[str, str]:
    """journald's native protocol, read independently of lvmd.service: `KEY=value\\n`, or `KEY\\n`
    + 64-bit little-endian length + bytes + `\\n`."""
    out, i = {}, 0
    while i < len(data):
        nl = data.index(b"\n", i)
        line = data[i:nl]
        if b"=" in line:
            k, v = line.split(b"=", 1)
            out[k.decode()] = v.decode()
            i = nl + 1
        else:
            n = struct.unpack("<Q", data[nl + 1:nl + 9])[0]
            out[line.decode()] = data[nl + 9:nl + 9 + n].decode()
            assert data[nl + 9 + n:nl + 10 + n] == b"\n"
            i = nl + 10 + n
    return out


class Datagrams:
    """A Unix datagram socket standing in for journald's or systemd's notify socket."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        os.chmod(self.path, 0o777)
        self.sock.settimeout(0.2)
        self.got: list[bytes] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.got.append(self.sock.recv(1 << 17))
            except (socket.timeout, OSError):
                pass

    def close(self) -> None:
        self._stop.set()
        self._t.join(1)
        self.sock.close()


def test_journal_entries_carry_structured_fields(tmp_path):
    sink = Datagrams(tmp_path / "journal.sock")
    h = JournalHandler("lvmd-test", socket_path=sink.path, site="hall")
    h.set_fields(role="acquire")
    lg = logging.getLogger("lvmd.test.journal")
    lg.addHandler(h)
    lg.setLevel(logging.DEBUG)
    try:
        lg.warning("device %s disconnected: %s", "cricket-A", "gone", extra={"device": "cricket-A",
                                                                            "event": "disconnected"})
        try:
            raise RuntimeError("boom")
        except RuntimeError:
            lg.exception("fusing failed")
        time.sleep(0.5)
    finally:
        lg.removeHandler(h)
        h.close()
        sink.close()
    first, second = (parse_journal_entry(d) for d in sink.got)
    assert first["MESSAGE"] == "device cricket-A disconnected: gone"
    assert (first["PRIORITY"], first["SYSLOG_IDENTIFIER"], first["LVMD_SITE"], first["LVMD_ROLE"]) == \
        ("4", "lvmd-test", "hall", "acquire")
    assert (first["LVMD_DEVICE"], first["LVMD_EVENT"]) == ("cricket-A", "disconnected")
    assert first["CODE_FUNC"] == "test_journal_entries_carry_structured_fields"
    assert second["PRIORITY"] == "3" and "RuntimeError: boom" in second["MESSAGE"]   # multi-line: binary form


def test_notify_speaks_sd_notify(tmp_path, monkeypatch):
    sink = Datagrams(tmp_path / "notify.sock")
    monkeypatch.setenv("NOTIFY_SOCKET", sink.path)
    assert notify("READY=1", "STATUS=ok")
    time.sleep(0.4)
    sink.close()
    assert sink.got == [b"READY=1\nSTATUS=ok"]
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert not notify("READY=1")


def _unprivileged_prefix(workdir: Path) -> list[str] | None:
    """`setpriv` to nobody when we are root and nobody can read this checkout; else None."""
    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        return None
    prefix = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]
    probe = subprocess.run([*prefix, sys.executable, "-c", f"import sys; sys.path.insert(0, {str(ROOT)!r}); "
                            f"import lvmd.cli; open({str(workdir / 'probe')!r}, 'w')"],
                           capture_output=True, text=True, cwd=str(workdir))
    return prefix if probe.returncode == 0 else None


def _run_as_a_service(workdir: Path, prefix: list[str]) -> dict:
    """`lvmd sim` + `lvmd run --record` as systemd would run them: $NOTIFY_SOCKET, $WATCHDOG_USEC,
    logs to the journal socket; then SIGTERM."""
    journal = Datagrams(workdir / "journal.sock")
    notify_sink = Datagrams(workdir / "notify.sock")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    site = workdir / "site.toml"
    sim = subprocess.Popen([*prefix, sys.executable, "-m", "lvmd.cli", "sim", "--scenario", "mscms1", "--clean",
                            "--site-out", str(site), "--dir", str(workdir), "--zenoh", "tcp/127.0.0.1:9"],
                           env=env, cwd=str(workdir), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           start_new_session=True)
    from lvmd.procs import free_port, stop_group
    try:
        t_end = time.monotonic() + 20
        while not site.exists():
            assert time.monotonic() < t_end and sim.poll() is None, "simulator did not start"
            time.sleep(0.1)
        run_env = {**env, "NOTIFY_SOCKET": notify_sink.path, "WATCHDOG_USEC": "2000000",
                   "LVMD_JOURNAL_SOCKET": journal.path}
        run = subprocess.Popen([*prefix, sys.executable, "-m", "lvmd.cli", "--log", "journal", "run", "--site",
                                str(site), "--listen", f"tcp/127.0.0.1:{free_port()}", "--record",
                                str(workdir / "rec"), "--gzip"],
                               env=run_env, cwd=str(workdir), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True, start_new_session=True)
        time.sleep(6.0)
        os.killpg(run.pid, signal.SIGTERM)
        out, _ = run.communicate(timeout=30)
        time.sleep(0.3)
    finally:
        stop_group(sim)
        journal.close()
        notify_sink.close()
    return {"rc": run.returncode, "out": out, "journal": [parse_journal_entry(d) for d in journal.got],
            "notify": [d.decode() for d in notify_sink.got], "rec": workdir / "rec"}


def _check_service_run(r: dict) -> None:
    assert r["rc"] == 0, r["out"]
    states = r["notify"]
    assert states[0].startswith("READY=1") and states[-1] == "STOPPING=1", states
    assert states.count("WATCHDOG=1") >= 3, states              # every ≤ 1 s for 6 s (half of 2 s)
    entries = r["journal"]
    assert all(e["SYSLOG_IDENTIFIER"] == "lvmd" and e["LVMD_SITE"] == "mscms1" for e in entries)
    connected = {e.get("LVMD_DEVICE") for e in entries if e.get("LVMD_EVENT") == "connected"}
    assert connected == {"cricket-A", "cricket-B"}, entries
    # the recording is whole: every line of every gzip member parses, and observations were kept
    rec = r["rec"]
    for dev in ("cricket-A", "cricket-B"):
        with gzip.open(rec / f"{dev}.rec.jsonl.gz", "rt") as f:
            lines = [json.loads(x) for x in f]
        assert lines[0]["format"] == "lvm.rec/2" and sum(e.get("ev") == "rx" for e in lines) > 10
    obs = [json.loads(x) for x in (rec / "observations.jsonl").read_text().splitlines()]
    assert len(obs) > 20
    assert "recording" in r["out"] and "closed" in r["out"]


def test_sigterm_closes_recordings_whole_under_systemd_protocols(tmp_path):
    _check_service_run(_run_as_a_service(tmp_path, []))


def test_the_daemon_runs_as_an_unprivileged_user():
    """The same, as uid/gid 65534 with no supplementary groups: nothing of lvmd needs root."""
    work = Path(tempfile.mkdtemp(prefix="lvmd-unpriv-"))
    os.chmod(work, 0o777)
    try:
        prefix = _unprivileged_prefix(work)
        if prefix is None:
            pytest.skip("needs root, setpriv, and a checkout that user nobody can read")
        r = _run_as_a_service(work, prefix)
        _check_service_run(r)
        assert (work / "rec").stat().st_uid == 65534
    finally:
        shutil.rmtree(work, ignore_errors=True)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs systemd-analyze")
def test_installed_units_verify(tmp_path):
    lvmd = shutil.which("lvmd") or str(Path(sys.executable).parent / "lvmd")
    stage = tmp_path / "stage"
    out = subprocess.run(["bash", str(ROOT / "packaging/install.sh"), "--root", str(stage), "--lvmd", lvmd],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    units = stage / "etc/systemd/system"
    shutil.copy(units / "lvmd@.service", units / "lvmd@hall.service")
    v = subprocess.run(["systemd-analyze", "verify", str(units / "lvmd@hall.service"), str(units / "lvmd-router.service")],
                       capture_output=True, text=True, timeout=60)
    complaints = [x for x in (v.stdout + v.stderr).splitlines() if x.strip()]
    assert v.returncode == 0 and not complaints, complaints
    text = (units / "lvmd@hall.service").read_text()
    assert f"ExecStart={lvmd} run $LVMD_SITE_ARGS $LVMD_RUN_ARGS" in text and "User=lvmd" in text
    assert 'Environment="LVMD_SITE_ARGS=--site /etc/lvmd/%i.toml"' in text


UDEV_KEYS = {"SUBSYSTEM", "KERNEL", "KERNELS", "ATTR", "ATTRS", "ENV", "GROUP", "MODE", "SYMLINK", "DRIVERS"}


def test_udev_rules_are_well_formed_and_cover_the_device_families():
    """udevadm verify is newer than this machine's systemd (252): a check of udev's rule grammar
    (KEY[{attr}] OP "value", comma-separated; match keys use ==/!=, assignments =/+=/:=)."""
    text = (ROOT / "packaging/udev/70-lvmd.rules").read_text()
    rules = [x for x in text.splitlines() if x.strip() and not x.lstrip().startswith("#")]
    pair = re.compile(r'^\s*([A-Z]+)(\{[A-Za-z_]+\})?\s*(==|!=|\+=|:=|=)\s*"([^"]*)"\s*$')
    for r in rules:
        for part in r.split('",'):
            part = part if part.endswith('"') else part + '"'
            m = pair.match(part)
            assert m, f"not a udev key: {part!r} in {r!r}"
            key, attr, op, value = m.groups()
            assert key in UDEV_KEYS, key
            assert (op in ("==", "!=")) == (key in ("SUBSYSTEM", "KERNEL", "KERNELS", "ATTRS", "DRIVERS")
                                           or (key in ("ATTR", "ENV") and op in ("==", "!="))), r
        assert 'GROUP="lvmd"' in r and 'MODE="0660"' in r
    joined = "\n".join(rules)
    for vid_pid in ("0403", "10c4", "1a86", "067b", "057E:0306", "057E:0330", "1d50", "28de"):
        assert vid_pid in joined, vid_pid
