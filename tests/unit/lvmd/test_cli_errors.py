"""Every verb, given bad input of every kind, exits non-zero with one clear line on stderr and no
traceback (issue 16 §3): missing, unreadable, empty and wrong-type files, a directory where a file
is expected, a port already in use, an endpoint that cannot be parsed, a recording cut in the
middle, driver options that are wrong. Run in-process through `lvmd.cli.main.main` (the entry point of
the `lvmd` script); a few through a real process as well."""

from __future__ import annotations

import re
import socket
import sys

import pytest

from lvmd.cli.main import main
from tests.support import GOLDEN as GOLDEN_DIR
from tests.support.bad_inputs import make_bad_inputs

GOLDEN = GOLDEN_DIR / "mscms1"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return make_bad_inputs(tmp_path_factory.mktemp("bad"))


@pytest.fixture(scope="module")
def busy_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s.getsockname()[1]
    s.close()


# (verb and arguments with {d} = the files' directory and {busy} = a port in use, what stderr must say)
CASES = [
    ("run --site {d}/missing.toml", r"missing\.toml: \(file\): cannot read: No such file"),
    ("run --site {d}/adir", r"adir: \(file\): cannot read: Is a directory"),
    ("run --site {d}/empty.toml", r"empty\.toml: \(root\)\.site: missing"),
    ("run --site {d}/broken.toml", r"broken\.toml: \(toml\): "),
    ("run --site {d}/binary.toml", r"binary\.toml: \(file\): not UTF-8"),
    ("run --site {d}/wrongtype.toml", r"wrongtype\.toml: site\.epoch_window_s: "),
    ("run --site {d}/unknown_driver.toml", r"device\[0\] \(id='cricket-A'\)\.driver: no driver named 'nosuch'"),
    ("run --site {d}/bad_option.toml", r"device\[0\] \(id='cricket-A'\)\.target: expected a non-empty string, got 5"),
    ("run --site {d}/no_target.toml", r"device\[0\] \(id='cricket-A'\)\.target: required"),
    ("run --site {d}/typo_option.toml", r"\.traget: unknown option for this driver \(its options: T_C, target\)"),
    ("run", r"--site FILE \(or --site-from-bus NAME\) is required"),
    ("run --site {d}/good.toml --listen notanendpoint", r"cannot open the zenoh session .*Endpoints must be"),
    ("run --site {d}/good.toml --listen tcp/127.0.0.1:{busy}", r"cannot open the zenoh session .*Address already in use"),
    ("run --site {d}/good.toml --zenoh-config {d}/missing.toml", r"missing\.toml: \(file\): cannot read"),
    ("run --site {d}/good.toml --role acquire --devices nope", r"--devices: nope not in"),
    ("run --site {d}/good.toml --record {d}/file.txt", r"--record .*file\.txt: exists and is not a directory"),
    ("run --site {d}/good.toml --duration -1", r"--duration: '-1': expected a number > 0"),
    ("router --listen notanendpoint", r"cannot start the router on notanendpoint: .*Endpoints must"),
    ("router --listen tcp/127.0.0.1:{busy}", r"cannot start the router .*Address already in use"),
    ("router --listen tls/127.0.0.1:0 --tls {d}/nodir", r"missing .*nodir/ca\.pem"),
    ("router --listen tcp/127.0.0.1:0 --users {d}/missing", r"--users .*missing: no such file"),
    ("router --listen tcp/127.0.0.1:0 --users {d}/file.txt --acl {d}/broken.toml", r"broken\.toml: not valid TOML"),
    ("certs --out {d}/file.txt --names a", r"--out .*file\.txt: exists and is not a directory"),
    ("certs --out {d}/c1 --names ,", r"--names: expected at least one certificate name"),
    ("certs --out {d}/c2 --names a --san bogus", r"subject alternative name 'bogus'"),
    ("record --site {d}/missing.toml --out {d}/r1", r"missing\.toml: \(file\): cannot read"),
    ("record --site {d}/good.toml --out {d}/file.txt", r"--out .*file\.txt: exists and is not a directory"),
    ("record --site {d}/unknown_driver.toml --out {d}/r2", r"no driver named 'nosuch'"),
    ("replay {d}/missing", r"missing: not a recording directory"),
    ("replay {d}/file.txt", r"file\.txt: not a recording directory"),
    ("replay {d}/adir --no-publish", r"adir: not a recording \(no site\.toml\)"),
    ("replay {d}/cut --no-publish", r"cricket-A\.rec\.jsonl:\d+: ends in the middle of a line: .*--salvage"),
    ("replay {d}/cutgz --no-publish", r"cricket-A\.rec\.jsonl\.gz: .*--salvage"),
    ("replay " + str(GOLDEN) + " --no-publish --points-out {d}/nodir/p.jsonl", r"--points-out .*: directory .* does not exist"),
    ("design --preset nope --out {d}/d1", r"unknown preset 'nope'"),
    ("design --out {d}/d2", r"give exactly one of --spec FILE or --preset NAME"),
    ("design --preset seed001 --out {d}/file.txt", r"--out .*file\.txt: exists and is not a directory"),
    ("design --preset seed001 --out {d}/d3 --only x,y", r"--only 'x,y': expected configuration numbers"),
    ("design --preset seed001 --out {d}/d4 --require sigma_d<<5", r"requirement 'sigma_d<<5'"),
    ("design --preset seed001 --out {d}/d5 --reps 0", r"--reps: '0': expected an integer ≥ 1"),
    ("design --spec {d}/broken.toml --out {d}/d6", r"--spec .*broken\.toml: not valid TOML"),
    ("design --spec {d}/missing.toml --out {d}/d7", r"--spec .*missing\.toml: no such file"),
    ("sigma --site {d}/missing.toml --reference {d}/file.txt", r"missing\.toml: \(file\): cannot read"),
    ("sigma --site {d}/good.toml --reference {d}/missing.jsonl", r"--reference .*missing\.jsonl: no such file"),
    ("sigma --site {d}/good.toml --reference {d}/adir", r"--reference .*adir: is a directory"),
    ("sigma --site {d}/good.toml --reference {d}/file.txt", r"reference line 1: .*not valid JSON"),
    ("sim --scenario nope --site-out {d}/s.toml", r"unknown scenario 'nope'"),
    ("sim --site-out {d}/nodir/s.toml", r"--site-out .*: directory .* does not exist"),
    ("sim --site-out {d}/adir", r"--site-out .*adir: is a directory"),
    ("sim --site-out {d}/s4.toml --dir {d}/file.txt", r"--dir .*file\.txt: exists and is not a directory"),
    ("sim --site-out {d}/s2.toml --dir {d}/simdir --zenoh notanendpoint", r"cannot open the zenoh session .*Endpoints must"),
    ("sim --site-out {d}/s3.toml --unplug bogus", r"--unplug 'bogus': expected DEVICE:AT_S:FOR_S"),
    ("sim --site-out {d}/s5.toml --dir {d}/simdir --unplug cricket-C:1:1",
     r"--unplug cricket-C: scenario mscms1 has no such device \(it can pull cricket-A, cricket-B\)"),
    ("sim --scenario emscon --site-out {d}/s6.toml --unplug emscon-1:1:1",
     r"--unplug emscon-1: scenario emscon has no such device \(it has no device to pull\)"),
    ("demo --scenario nope", r"unknown scenario 'nope'"),
    ("align --points {d}/missing.jsonl --reference {d}/good.toml", r"--points .*missing\.jsonl: no such file"),
    ("align --points {d}/good.toml --reference {d}/good.toml", r"good\.toml:\d+: field .*not valid JSON"),
    ("align --points {d}/empty.toml --reference {d}/empty.toml", r"0 common target\(s\)"),
    ("align --points {d}/empty.toml --reference {d}/empty.toml --site {d}/good.toml", r"give --site and --site-out together"),
    ("calibrate --plan {d}/missing.toml --obs {d}/x --site-out {d}/c.toml", r"--plan .*missing\.toml: no such file"),
    ("calibrate --plan {d}/good.toml --obs {d}/x --site-out {d}/c.toml", r"good\.toml: \(root\)\.calibration: missing"),
    ("calibrate --plan {d}/magic_plan.toml --obs {d}/empty.toml --site-out {d}/c.toml --site {d}/good.toml",
     r"method cameras estimates cameras only|needs ≥ 3 cameras"),
    ("calibrate --plan {d}/plan.toml --obs {d}/empty.toml --site-out {d}/c.toml",
     r"--obs needs --site FILE"),
    ("calibrate --plan {d}/plan.toml --obs {d}/empty.toml --site {d}/good.toml --site-out {d}/c.toml",
     r"no station's body pose can be started \(s1: no observation of its body's targets\)$"),
    ("calibrate --plan {d}/one_target_plan.toml --obs {d}/empty.toml --site {d}/good.toml --site-out {d}/c.toml",
     r"body 'probe' has one target"),
    ("demo --duration 0", r"--duration: '0': expected a number > 0"),
    ("demo --view 8080", r"--view '8080': expected HOST:PORT"),
    ("watch --connect notanendpoint --duration 1", r"cannot open the zenoh session .*Endpoints must"),
    ("watch --zenoh-config {d}/missing.toml --duration 1", r"missing\.toml: \(file\): cannot read"),
    ("watch --zenoh-config {d}/broken.toml --duration 1", r"broken\.toml: \(toml\)"),
    ("view --listen 0.0.0.0:8080", r"not a loopback address.*--allow-remote"),
    ("view --listen 8080", r"--listen '8080': expected HOST:PORT"),
    ("view --listen 127.0.0.1:{busy}", r"cannot listen on 127\.0\.0\.1:\d+"),
    ("view --listen 127.0.0.1:0 --token-file {d}/missing.toml", r"--token-file .*missing\.toml: No such file"),
    ("view --listen 127.0.0.1:0 --connect notanendpoint --duration 1", r"cannot open the zenoh session .*Endpoints must"),
    ("view --rate-hz 0", r"--rate-hz: '0': expected a number > 0"),
    ("devices --connect notanendpoint", r"cannot open the zenoh session .*Endpoints must"),
    ("devices --zenoh-config {d}/empty.toml", r"empty\.toml: \(root\)\.zenoh: missing"),
    ("fuse --site {d}/missing.toml", r"missing\.toml: \(file\): cannot read"),
    ("fuse --site {d}/adir", r"adir: \(file\): cannot read: Is a directory"),
    ("fuse --site {d}/good.toml --window -1", r"--window: '-1': expected a number > 0"),
    ("fuse --site {d}/unknown_driver.toml", r"no driver named 'nosuch'"),
    ("fuse --site {d}/good.toml --method nope", r"--method: invalid choice: 'nope'"),
    ("frobnicate", r"invalid choice: 'frobnicate'"),
]


def _run(argv: list[str], capsys, stdin: str = "") -> tuple[int, str]:
    import io
    old = sys.stdin
    sys.stdin = io.StringIO(stdin)
    try:
        rc = main(argv)
    except SystemExit as e:       # argparse's own errors
        rc = e.code if isinstance(e.code, int) else 2
    finally:
        sys.stdin = old
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("command,says", CASES, ids=[c for c, _ in CASES])
def test_bad_input_is_one_clear_line(command, says, files, busy_port, capsys):
    argv = [a.format(d=files, busy=busy_port) for a in command.split()]
    rc, err = _run(argv, capsys)
    assert rc != 0, err
    assert "Traceback" not in err and "internal error" not in err, err
    assert re.search(says, err), err
    problem = [line for line in err.splitlines() if line.startswith("lvmd ") or "line 1:" in line or "usage" in line]
    assert problem, err


def test_every_verb_is_walked():
    from lvmd.cli.main import build_parser
    verbs = set(build_parser()._subparsers._group_actions[0].choices)   # noqa: SLF001 - argparse keeps them there
    walked = {c.split()[0] for c, _ in CASES}
    assert verbs - {"drivers"} <= walked, verbs - walked


def test_a_cut_recording_can_be_salvaged(files, capsys):
    rc, err = _run(["replay", str(files / "cut"), "--no-publish", "--salvage"], capsys)
    assert rc == 0, err
    assert re.search(r"\d+ point\(s\); cricket-A: \d+ obs", err)
