"""Admission: may this observation enter fusion on this site? The one rule of the live loop,
`lvmd fuse`, `lvmd replay` and the engine (DESIGN.md §5, §9).

What is checked, in this order:
- site: the observation names this site;
- sensor: declared in the site file (its pose and model come from there);
- kind: one fusion uses (`SUPPORTED_KINDS`, and `tilt` from an inclinometer on a `[[body]]`); other
  kinds are valid on the wire and published for every subscriber, but not fused: a `not_fused`
  refusal, not a bad sample;
- target: null only for angular observations (a camera blob labelled by correspondence);
- covariance: one row per component of the kind, symmetric positive definite (`check_covariance`);
  `Observation.from_json` checks it already, observations made in-process are checked here.

Clock flags do not refuse: an observation flagged `clock_unsynced` (lvmd.clocks) carries its host
time and is fused on it; late observations are the live loop's matter (its wall clock), not this one.
Node-level filters (a fusion node's partition of the targets, warm-up duplicates) are the caller's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lvmd.errors import WireError
from lvmd.model import Observation, check_covariance
from lvmd.site import Site

#: Observation kinds the fusion engine turns into rows (lvmd.fusion.equations).
SUPPORTED_KINDS = ("distance", "angles", "hybrid")


@dataclass(frozen=True)
class Refusal:
    """Why an observation does not enter fusion. `reason` is the counter and diag event name
    (`wrong_site`, `unknown_sensor`, `not_fused`, `no_target`, `bad_covariance`); `bad` is False
    only for `not_fused`, a valid observation of a kind fusion does not use."""

    reason: str
    error: str

    @property
    def bad(self) -> bool:
        return self.reason != "not_fused"


def refusal(site: Site, obs: Observation, check_cov: bool = True) -> Refusal | None:
    """None if `obs` may be fused on `site`, else why not. `check_cov=False` for observations
    whose covariance was checked when they were decoded (`Observation.from_json`)."""
    if obs.site != site.name:
        return Refusal("wrong_site", f"site {obs.site!r} is not {site.name!r}")
    if obs.sensor not in site.sensors:
        return Refusal("unknown_sensor", f"sensor {obs.sensor!r} is not declared in {site.source}")
    if obs.kind == "tilt" and site.body_of_tilt(obs.sensor) is not None:
        pass  # an inclinometer on a rigid body: fused with the body's pose (lvmd.fusion.bodies)
    elif obs.kind not in SUPPORTED_KINDS:
        return Refusal("not_fused", f"sensor {obs.sensor!r}: kind {obs.kind!r} is not fused by this engine version")
    if obs.target is None and obs.kind != "angles":
        return Refusal("no_target", "field 'target': null is only meaningful for angular (camera) observations")
    if check_cov:
        n = len(obs.components)
        cov = np.asarray(obs.cov, dtype=float)
        if cov.shape != (n, n):
            return Refusal("bad_covariance", f"cov: expected {n}×{n} for kind {obs.kind!r}, got shape {cov.shape}")
        try:
            check_covariance(cov)
        except WireError as e:
            return Refusal("bad_covariance", str(e))
    return None
