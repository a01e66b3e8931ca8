"""Observations of epochs into the batched GLS's arrays (`ObsBatch`): the sensor geometry from the
site, each observation's own value and covariance."""

from __future__ import annotations

from lvmd.fusion.admission import SUPPORTED_KINDS
from lvmd.fusion.equations import ObsBatch
from lvmd.model import Observation
from lvmd.site import Site


def build_batch(site: Site, jobs: list[list[Observation]]) -> ObsBatch:
    """One ObsBatch row-set per job (a target's observations in one epoch), from the site geometry
    and each observation's own value and covariance."""
    counts = [[sum(o.kind == k for o in job) for k in SUPPORTED_KINDS] for job in jobs]
    Nd, Na, Nh = (max([c[i] for c in counts], default=0) for i in range(3))
    b = ObsBatch.allocate(len(jobs), Nd, Na, Nh)
    for i, job in enumerate(jobs):
        kd = ka = kh = 0
        for o in job:
            s = site.sensors[o.sensor]
            if o.kind == "distance":
                b.d_pos[i, kd], b.d_val[i, kd], b.d_var[i, kd] = s.position, o.values["d"], o.cov[0, 0]
                b.d_front[i, kd], b.d_mask[i, kd] = s.boresight, True
                kd += 1
            elif o.kind == "angles":
                b.a_pos[i, ka], b.a_R[i, ka] = s.position, s.R
                b.a_val[i, ka] = (o.values["theta"], o.values["phi"])
                b.a_cov[i, ka], b.a_mask[i, ka] = o.cov, True
                ka += 1
            else:
                b.h_pos[i, kh], b.h_R[i, kh] = s.position, s.R
                b.h_val[i, kh] = (o.values["d"], o.values["theta"], o.values["phi"])
                b.h_cov[i, kh], b.h_mask[i, kh] = o.cov, True
                kh += 1
    return b
