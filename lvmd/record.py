"""Recording and replay (issue 5 item 6; file format in docs/recording.md).

`record` runs the daemon as `lvmd run` does, with every device's transport tapped
(`drivers.recording.RecordingIO`): DIR holds `site.toml` (the site as loaded), one `<device>.rec.jsonl`
per device (a `lvm.rec/2` header naming device, driver, transport, settings and date, then every
open, close, error and every chunk of bytes, CAN frame or HID report in both directions with its
host time), and `observations.jsonl` (every observation as published).

`replay` feeds a recording through the same drivers (`drivers.replay.ReplayIO`: the recorded input at
its recorded times, a virtual clock) and the same device clocks. With `pace="fast"` each device is
replayed in turn, the observations are merged in order of arrival and fused by the offline path of
`lvmd fuse`: deterministic, so replaying twice gives identical points. With `pace="recorded"` the
devices run in threads at the recorded pace and a live fusion loop fuses what they publish.
"""

from __future__ import annotations

import gzip
import io
import logging
import platform
import shutil
import threading
import time
import zlib
from collections import Counter
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

from drivers import driver_class
from drivers.recording import SALVAGE_HINT, RecordingError, RecordingIO, RecordWriter, read_recording
from drivers.replay import ReplayIO
from lvmd import __version__
from lvmd.clocks import DeviceTime
from lvmd.model import Observation
from lvmd.sequence import SeqStamper
from lvmd.site import Site
from lvmd.siteload import load_site
from lvmd.tables import dump_site_toml

log = logging.getLogger("lvmd.record")

SITE_FILE = "site.toml"
OBS_FILE = "observations.jsonl"
REC_SUFFIXES = (".rec.jsonl", ".rec.jsonl.gz")


def _open_text(path: str | Path, mode: str) -> IO[str]:
    if str(path).endswith(".gz"):
        return io.TextIOWrapper(gzip.GzipFile(path, mode + "b"), encoding="utf-8")  # gzip.open's text mode
    return open(path, mode, encoding="utf-8")


def header_for(site: Site, device_id: str, provenance: dict[str, str] | None = None) -> dict[str, Any]:
    """The `lvm.rec/2` header of one device (gpsd-log style: what, how, when, where), with the
    recording's `provenance` (scenario, seed, who made it: `lvmd record --provenance K=V`) if any."""
    d = site.devices[device_id]
    extra = {"provenance": dict(provenance)} if provenance else {}
    return {
        "device": d.id,
        "driver": d.driver,
        "transport": d.transport,
        "settings": dict(d.options),
        "site": site.name,
        "date": datetime.now(UTC).isoformat(timespec="milliseconds"),
        "lvmd": __version__,
        "host": platform.node(),
        "python": platform.python_version(),
        **extra,
    }


class Recorder:
    """A recording directory being written: the site file, one `lvm.rec/2` file per device of this
    node and the observations they gave (`lvmd record`, `lvmd run --record`). `close()` (on
    SIGTERM as on a normal stop) ends every file whole: each line is flushed as it is written."""

    def __init__(
        self,
        site: Site,
        site_path: str | Path | None,
        out_dir: str | Path,
        compress: bool = False,
        provenance: dict[str, str] | None = None,
    ) -> None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        if site_path is not None:
            shutil.copyfile(site_path, out / SITE_FILE)
        else:  # a site from the config queryable
            (out / SITE_FILE).write_text(
                dump_site_toml(site.document, f"site {site.name} from {site.source}"), encoding="utf-8"
            )
        self.site = site
        self.out = out
        self.provenance = provenance
        self.suffix = REC_SUFFIXES[1] if compress else REC_SUFFIXES[0]
        #: One writer per device this node runs, made when the daemon asks for its transports.
        self.writers: dict[str, RecordWriter] = {}
        self._obs_file = open(out / OBS_FILE, "w", encoding="utf-8")  # noqa: SIM115 - open until close()
        self._obs_lock = threading.Lock()
        self.observations = 0

    def io_for(self, device_id: str) -> RecordingIO:
        w = self.writers[device_id] = RecordWriter(
            _open_text(self.out / f"{device_id}{self.suffix}", "w"), header_for(self.site, device_id, self.provenance)
        )
        return RecordingIO(w)

    def keep(self, obs: Observation) -> None:
        with self._obs_lock:
            if not self._obs_file.closed:
                self._obs_file.write(obs.to_json() + "\n")
                self._obs_file.flush()
                self.observations += 1

    def attach(self, daemon) -> None:
        for s in daemon.supervisors:
            s.on_observation = self.keep

    def close(self) -> dict[str, int]:
        for w in self.writers.values():
            w.close()
        with self._obs_lock:
            self._obs_file.close()
        log.info(
            "recording %s closed: %d observation(s), events per device %s",
            self.out,
            self.observations,
            {d: w.events for d, w in self.writers.items()},
        )
        return {d: w.events for d, w in self.writers.items()}


def record(
    site_path: str,
    out_dir: str,
    duration_s: float | None,
    stop: threading.Event,
    compress: bool = False,
    on_point=None,
    provenance: dict[str, str] | None = None,
) -> dict[str, int]:
    """`lvmd record`: run the site's devices (and fusion) with every transport tapped; returns the
    number of events written per device."""
    from lvmd.daemon import Daemon

    site = load_site(site_path)
    rec = Recorder(site, site_path, out_dir, compress, provenance)
    daemon = Daemon(site, on_point=on_point, io_for=rec.io_for)
    rec.attach(daemon)
    daemon.start()
    try:
        stop.wait(duration_s)
    finally:
        daemon.stop()
        counts = rec.close()
    return counts


class ReplayLink:
    """The DeviceLink of a replayed driver: the supervisor's clock stamping and counters, and the
    observations kept (and published, when a bus is given)."""

    def __init__(self, device_id: str, driver_name: str, io: ReplayIO, bus=None) -> None:
        self.device_id = device_id
        self.io = io
        self.time = DeviceTime(driver_class(driver_name), device_id)
        self.bus = bus
        self.obs: list[Observation] = []
        self.diags: list[tuple[str, dict]] = []
        self.counters: Counter[str] = Counter()
        self.seq = SeqStamper()
        #: its observations go out as lvm.obs/1 only: lvmd's readers are told so (lvmd.plainobs)
        self._token = bus.announce_plain(f"replay-{device_id}") if bus is not None else None

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def observation(self, obs: Observation) -> None:
        for ev in self.time.observation(obs):
            self.diag(f"clock_{ev}", error=self.time.why(ev))
        self.seq.stamp(obs)
        self.counters["observations"] += 1
        self.obs.append(obs)
        if self.bus is not None:
            self.bus.put(self.bus.keys.obs(obs.sensor), obs.to_json())

    def clock_sample(self, t_device: float, t_host_ns: int) -> None:
        for ev in self.time.sample(t_device, t_host_ns):
            self.diag(f"clock_{ev}", error=self.time.why(ev))

    def diag(self, event: str, **fields: Any) -> None:
        self.counters[f"diag:{event}"] += 1
        self.diags.append((event, fields))
        if self.bus is not None:
            self.bus.diag(f"device/{self.device_id}", event, t_ns=self.io.now_ns(), replay=True, **fields)

    def connected(self, up: bool, reason: str = "") -> None:
        self.counters["connects" if up else "disconnects"] += 1

    def count(self, counter: str, n: int = 1) -> None:
        self.counters[counter] += n


def recordings(directory: str | Path) -> dict[str, Path]:
    """device id → recording file of a recording directory."""
    out = {}
    for p in sorted(Path(directory).iterdir()):
        for suf in REC_SUFFIXES:
            if p.name.endswith(suf):
                out[p.name[: -len(suf)]] = p
    return out


def _read_text(path: Path, salvage: bool) -> str:
    """A recording's text; a gzip stream that ends early is a RecordingError, or with `salvage`
    what could be decompressed before the cut."""
    parts: list[str] = []
    try:
        with _open_text(path, "r") as f:
            while chunk := f.read(1 << 16):
                parts.append(chunk)
    except (EOFError, gzip.BadGzipFile, zlib.error, UnicodeDecodeError) as e:
        if not salvage:
            raise RecordingError(f"{path}: {e}: {SALVAGE_HINT}") from None
    return "".join(parts)


def _load(directory: str | Path, salvage: bool = False) -> tuple[Site, dict[str, tuple[dict, list]]]:
    d = Path(directory)
    if not (d / SITE_FILE).is_file():
        raise RecordingError(f"{d}: not a recording (no {SITE_FILE})")
    site = load_site(d / SITE_FILE)
    recs = {}
    for dev, path in recordings(d).items():
        if dev not in site.devices:
            raise RecordingError(f"{path}: device {dev!r} is not in {d / SITE_FILE}")
        recs[dev] = read_recording(str(path), io.StringIO(_read_text(path, salvage)), salvage)
    if not recs:
        raise RecordingError(f"{d}: no *.rec.jsonl files")
    return site, recs


def replay_device(
    site: Site,
    device_id: str,
    events: list,
    pace: str = "fast",
    bus=None,
    t0_ns: int | None = None,
    cancel: threading.Event | None = None,
) -> ReplayLink:
    """Run one device's driver over its recording until the recording ends or `cancel` is set."""
    stop = threading.Event()
    rio = ReplayIO(events, stop, pace, t0_ns, cancel)
    dev = site.devices[device_id]
    link = ReplayLink(device_id, dev.driver, rio, bus)
    try:
        driver_class(dev.driver)(dev, site, link).run(stop)
    finally:
        link.close()
    return link


def merged_observations(
    site: Site, recs: dict[str, tuple[dict, list]], bus=None, cancel: threading.Event | None = None
) -> tuple[list[Observation], dict]:
    """Every device replayed in turn (fast), its observations merged in the order the live loop saw
    them: arrival time, then device, then the driver's order. Also the links, per device."""
    links = {dev: replay_device(site, dev, events, "fast", bus, cancel=cancel) for dev, (_, events) in recs.items()}
    keyed = sorted(
        (o.t_host_ns if o.t_host_ns is not None else o.t_ns, di, k, o)
        for di, dev in enumerate(sorted(links))
        for k, o in enumerate(links[dev].obs)
    )
    return [o for *_, o in keyed], links


def replayed_observations(directory: str, salvage: bool = False) -> tuple[Site, list[Observation]]:
    """The site of a recording and its observations as a fast replay makes them (`lvmd calibrate
    --replay`)."""
    site, recs = _load(directory, salvage)
    return site, merged_observations(site, recs)[0]


def replay(
    directory: str,
    pace: str = "fast",
    points_out: IO[str] | None = None,
    bus=None,
    method: str = "cooperative",
    errors: IO[str] | None = None,
    salvage: bool = False,
    cancel: threading.Event | None = None,
) -> dict[str, Any]:
    """`lvmd replay`: returns a summary (observations and diag events per device, points).
    `cancel` (a signal) ends every device's replay where it is; what was replayed is fused."""
    site, recs = _load(directory, salvage)
    cancel = cancel or threading.Event()
    summary: dict[str, Any] = {"devices": {}, "points": 0, "stopped": False}
    if errors is not None:
        print(_what_is_replayed(directory, recs, pace), file=errors, flush=True)
    if pace == "fast":
        merged, links = merged_observations(site, recs, bus, cancel)
        summary["points"] = _fuse(site, merged, points_out, bus, method, errors)
    else:
        from lvmd.fusion_loop import FusionLoop

        points: Counter[str] = Counter()

        def on_point(p):
            points["n"] += 1
            if points_out is not None:
                points_out.write(p.to_json() + "\n")

        if bus is None:
            raise ValueError("a replay at the recorded pace publishes as live: it needs a bus")
        t_rec0 = min(events[0]["t"] for _, events in recs.values() if events)
        offset = time.time_ns() - t_rec0  # the fusion loop runs on the recording's time
        loop = FusionLoop(site, bus, on_point, now_ns=lambda: time.time_ns() - offset, plain_obs=True)
        loop.start()
        links = {}
        threads = []
        for dev, (_, events) in recs.items():

            def run(dev=dev, events=events):
                links[dev] = replay_device(site, dev, events, "recorded", bus, t_rec0, cancel)

            threads.append(threading.Thread(target=run, name=f"replay-{dev}", daemon=True))
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        cancel.wait(0.6)  # the loop's grace for the last epochs
        loop.stop()
        summary["points"] = points["n"]
    summary["stopped"] = cancel.is_set()
    for dev, link in sorted(links.items()):
        summary["devices"][dev] = {"observations": len(link.obs), "counters": dict(link.counters)}
    return summary


def _what_is_replayed(directory: str, recs: dict, pace: str) -> str:
    """The replay's first line: what it reads, how long it lasts at the recorded pace."""
    times = [e["t"] for _, events in recs.values() for e in events[:1] + events[-1:]]
    span_s = (max(times) - min(times)) / 1e9 if times else 0.0
    n = sum(len(events) for _, events in recs.values())
    how = "at the recorded pace; Ctrl-C stops" if pace == "recorded" else "fast"
    return f"replay: {directory}: {len(recs)} device(s), {n} event(s) over {span_s:.1f} s, {how}"


def _fuse(site: Site, merged: list[Observation], points_out, bus, method, errors) -> int:
    """Fuse the merged observations with `lvmd fuse`'s code; fusion's remarks are counted by text
    (a tilt sensor says the same thing every epoch) and printed once each."""
    from lvmd.fusion.offline import fuse_observations

    remarks: Counter[str] = Counter()
    n = 0

    def on_point(p) -> None:
        nonlocal n
        n += 1
        text = p.to_json()
        if points_out is not None:
            points_out.write(text + "\n")
        if bus is not None:
            bus.put(bus.keys.point(p.target), text)

    fuse_observations(
        site,
        enumerate(merged, start=1),
        on_point,
        lambda k, msg: remarks.update([f"observation {k}: {msg}"]),
        lambda t_ns, msg: remarks.update([msg]),
        method,
    )
    if errors is not None:
        for text, count in sorted(remarks.items()):
            print(f"replay: {count} × {text}", file=errors)
    return n
