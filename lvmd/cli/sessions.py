"""The verbs' zenoh sessions, all through lvmd.bus: a node's own settings, a client that waits
for its router, a site taken from the config queryable."""

from __future__ import annotations

import logging
import threading
import time

from lvmd.errors import BusError, SiteError

log = logging.getLogger("lvmd")


def node_settings(args):
    """This node's zenoh settings from --zenoh-config FILE (a [zenoh] table), or None."""
    from lvmd.site import load_zenoh_file

    return load_zenoh_file(args.zenoh_config) if getattr(args, "zenoh_config", None) else None


def as_client(zen, endpoint: str) -> None:
    """Join `endpoint` as a zenoh client instead of listening: as a peer a node expects to reach the
    other peers directly, which fails across hosts and namespaces (measured in tests/e2e/test_netns.py)."""
    zen.mode, zen.connect, zen.listen = "client", [endpoint], []


BUS_RETRY_S = 1.0


def open_bus(site: str, zen, stop: threading.Event):
    """The node's zenoh session. A client whose router is not up yet (or restarting) waits for it,
    retrying every second, instead of exiting: nodes may start in any order. None if stopped."""
    from lvmd.bus import Bus

    said = False
    while True:
        try:
            return Bus(site, zen)
        except BusError as e:
            if zen.mode != "client":
                raise
            if not said:
                log.warning("%s; retrying every %.0f s", e, BUS_RETRY_S)
                said = True
        if stop.wait(BUS_RETRY_S):
            return None


def site_from_bus(args, stop: threading.Event):
    """`--site-from-bus NAME`: the site served on the config queryable, joined with this node's
    own [zenoh] settings (from --zenoh-config FILE and --connect); retried until --wait-config runs out."""
    from lvmd.site import MAX_SITE_BYTES, ZenohSettings
    from lvmd.siteload import site_from_document

    zen = node_settings(args) or ZenohSettings(mode="client", listen=[], connect=[])
    if args.connect:
        as_client(zen, args.connect)
    bus = open_bus(args.site_from_bus, zen, stop)
    if bus is None:
        return None, None  # stopped (SIGTERM) before the bus could be joined
    deadline = time.monotonic() + args.wait_config
    while True:
        docs = bus.get_json(bus.keys.config, timeout_s=2.0, max_bytes=MAX_SITE_BYTES)
        if docs or time.monotonic() > deadline or stop.is_set():
            break
        log.info("waiting for the site config on %s (%s)", bus.keys.config, zen.connect or zen.listen)
        stop.wait(0.5)
    if not docs and stop.is_set():
        bus.close()
        return None, None
    if not docs:
        bus.close()
        raise SiteError(
            f"bus:{args.site_from_bus}", "(config)", f"no node answered {bus.keys.config} within {args.wait_config:g} s"
        )
    if any(d != docs[0] for d in docs[1:]):
        log.warning("%d nodes answered %s with different site documents; using the first", len(docs), bus.keys.config)
    site = site_from_document(docs[0], f"bus:{bus.keys.config}")
    site.zenoh = zen
    log.info(
        "site %s from %s: %d sensor(s), %d device(s)", site.name, bus.keys.config, len(site.sensors), len(site.devices)
    )
    return site, bus


def client_bus(args, site: str):
    """A tool's session: --zenoh-config FILE (credentials, TLS) and/or --connect EP."""
    from lvmd.bus import Bus, client_settings

    zen = node_settings(args)
    if zen is None:
        zen = client_settings(args.connect)
    elif args.connect:
        as_client(zen, args.connect)
    return Bus(site, zen)
