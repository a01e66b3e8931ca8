"""Helpers: run the Cricket simulator's bytes through the real driver and fusion, without a pty."""

from __future__ import annotations

import numpy as np

from drivers.cricket import CricketDriver, LineFramer
from lvmd.fusion.engine import fuse_epochs
from lvmd.fusion.epochs import EpochBuilder
from lvmd.site import parse_site
from sims.cricket import site_document
from tests.support.links import RecordingLink


def observations_from_world(world, duration_s: float):
    """Simulated lines → the Cricket driver's byte handler → observations, in time order."""
    site = parse_site(site_document(world, {lst.device_id: "loop://" for lst in world.listeners}), "<sim>")
    links = {d: RecordingLink() for d in site.devices}
    drivers = {d: CricketDriver(site.devices[d], site, links[d]) for d in site.devices}
    framers = {d: LineFramer() for d in site.devices}
    for r in world.advance(duration_s):
        drivers[r.listener].handle_bytes(r.line, framers[r.listener], int(r.t * 1e9))
    obs = sorted((o for l in links.values() for o in l.obs), key=lambda o: o.t_ns)
    return site, obs, links


def fused_reports(site, obs):
    builder = EpochBuilder(site)
    epochs = []
    for o in obs:
        epochs += builder.add(o)
    epochs += builder.flush()
    return fuse_epochs(site, epochs)


def still_truth(world, epoch):
    """The probe pose if it did not move during the epoch, else None."""
    ts = [o.t_ns / 1e9 for o in epoch.observations]
    p0, p1 = world.motion.pose(min(ts)), world.motion.pose(max(ts))
    if p0.moving or p1.moving or not np.allclose(p0.A, p1.A):
        return None
    return p0
