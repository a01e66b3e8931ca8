"""`lvmd replay --usbmon CAPTURE`: a Linux usbmon capture of Lighthouse receivers through the same
decoder as live (drivers/lighthouse_*), as lvm.obs/1 observations (issue 31 item 3). No site file
needed: `--site-out` writes the one the capture implies (docs/protocols/lighthouse.md)."""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

from lvmd.cli.args import in_file, out_file
from lvmd.errors import UsageError


def run(args: argparse.Namespace, stop: threading.Event) -> int:
    """Decode, write --obs-out and --site-out, publish unless --no-publish; 2 for a capture that
    could not be read to its end (everything before the bad record is kept and written)."""
    from drivers.lighthouse_obs import decode_observations, site_document
    from lvmd.tables import dump_site_toml

    capture = in_file(args.usbmon, "--usbmon")
    if args.obs_out is None and args.site_out is None and args.no_publish:
        raise UsageError("--usbmon with --no-publish needs --obs-out or --site-out: nothing would come out")
    for flag in ("obs_out", "site_out"):
        if getattr(args, flag):
            out_file(getattr(args, flag), "--" + flag.replace("_", "-"))
    print(f"replay: {capture}: decoding", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    dec = decode_observations(capture)
    doc = site_document(dec, capture)
    for st in sorted(dec.stations.values(), key=lambda s: s.id):
        ootx = f"OOTX {st.info.id:08x}" if st.info else "no OOTX frame decoded (angles uncalibrated)"
        how = "measured" if st.sigma_plane is not None else "one tick, not measured"
        print(f"replay: station {st.id}: {st.hits} observation(s), {ootx}, plane σ {st.sigma * 1e6:.1f} µrad ({how})",
              file=sys.stderr)  # fmt: skip
    for d in dec.devices:
        c = d.receiver.counters
        tilts = sum(1 for o in dec.observations if o.kind == "tilt" and o.sensor == f"{d.serial}:imu")
        print(f"replay: device {d.serial} (bus {d.bus} address {d.address}): {tilts} tilt observation(s) of its IMU, "
              f"{c['reports']} report(s), "
              f"{c['before_config']} before its configuration, {c['malformed']} malformed, {c['unknown']} of other "
              f"kinds", file=sys.stderr)  # fmt: skip
    if args.site_out:
        Path(args.site_out).write_text(dump_site_toml(doc, f"lvmd replay --usbmon {Path(capture).name}"), "utf-8")
    if args.obs_out:
        with open(args.obs_out, "w", encoding="utf-8") as f:
            for o in dec.observations:
                f.write(o.to_json() + "\n")
    published = 0 if args.no_publish else _publish(args, doc, dec.observations, stop)
    for e in dec.errors:
        print(f"lvmd replay: {e}", file=sys.stderr)
    print(f"lvmd replay: {'stopped; ' if stop.is_set() else ''}{len(dec.observations)} observation(s) from "
          f"{len(dec.stations)} station(s) and {len(dec.devices)} device(s) in {time.monotonic() - t0:.1f} s"
          f"{f', {published} published' if not args.no_publish else ''}", file=sys.stderr)  # fmt: skip
    return 2 if dec.errors else 0


def _publish(args: argparse.Namespace, doc: dict, observations: list, stop: threading.Event) -> int:
    """Publish as live on obs/<station> (lvm.obs/1, with an obsjson token so lvmd's readers take
    them); at the recorded pace, spaced by their t_ns."""
    from lvmd.bus import Bus
    from lvmd.site import site_from_document

    site = site_from_document(doc, "<capture>")
    if args.listen:
        site.zenoh.listen = [args.listen]
    bus = Bus(site.name, site.zenoh)
    token = bus.announce_plain("replay-usbmon")
    print(f"replay: publishing {len(observations)} observation(s) on lvm/@v1/{site.name}/obs/<sensor> "
          f"({', '.join(site.zenoh.listen) or 'peer'}) at the {args.pace} pace; Ctrl-C stops", file=sys.stderr,
          flush=True)  # fmt: skip
    n = 0
    try:
        t_first, wall0 = (observations[0].t_ns if observations else 0), time.monotonic()
        for o in observations:
            if stop.is_set():
                break
            if args.pace == "recorded":
                wait = (o.t_ns - t_first) / 1e9 - (time.monotonic() - wall0)
                if wait > 0 and stop.wait(wait):
                    break
            bus.put(bus.keys.obs(o.sensor), o.to_json())
            n += 1
    finally:
        token.undeclare()
        bus.close()
    return n
