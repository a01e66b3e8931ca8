"""Issue 15 item 2: one admission. The live loop, `lvmd fuse`/replay (fuse_observations) and the
engine refuse the same observations for the same reasons (lvmd.fusion.admission)."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from lvmd.fusion.admission import Refusal, refusal
from lvmd.fusion.engine import fuse_epochs
from lvmd.fusion.epochs import Epoch
from lvmd.fusion.offline import fuse_observations
from lvmd.fusion_loop import FusionLoop
from lvmd.model import Observation
from lvmd.site import parse_site

SITE = {"site": {"name": "lab"},
        "sensor": [{"id": "s1", "kind": "distance", "position": [0.0, 0.0, 3.0], "sigma": {"d": 0.01}},
                   {"id": "t1", "kind": "tilt", "position": [0.0, 0.0, 0.0]}]}


def _obs(**change) -> Observation:
    o = Observation(site="lab", sensor="s1", target="A", t_ns=10**18, seq=1, kind="distance",
                    values={"d": 2.0}, cov=np.array([[1e-4]]))
    for k, v in change.items():
        setattr(o, k, v)
    return o


CASES = [
    ("wrong_site", dict(site="other")),
    ("unknown_sensor", dict(sensor="nosuch")),
    ("not_fused", dict(sensor="t1", kind="tilt", values={"roll": 0.0, "pitch": 0.0}, cov=np.eye(2) * 1e-8)),
    ("no_target", dict(target=None)),
    ("bad_covariance", dict(cov=np.array([[-1e-4]]))),
    ("bad_covariance", dict(cov=np.eye(2) * 1e-4)),
]


@pytest.fixture()
def site():
    return parse_site(copy.deepcopy(SITE), "lab.toml")


def test_a_good_observation_is_admitted(site):
    assert refusal(site, _obs()) is None


@pytest.mark.parametrize("reason,change", CASES, ids=[f"{r}-{i}" for i, (r, _) in enumerate(CASES)])
def test_every_path_refuses_for_the_same_reason(site, reason, change):
    obs = _obs(**change)
    r = refusal(site, obs)
    assert isinstance(r, Refusal) and r.reason == reason and r.bad == (reason != "not_fused")

    # offline (`lvmd fuse`, replay): a bad observation is a bad line, a kind not fused a remark
    bad, remarks, points = [], [], []
    fuse_observations(site, [(1, obs)], points.append, lambda n, m: bad.append(m), lambda t, m: remarks.append(m))
    assert (bad if r.bad else remarks) == [r.error] and not points

    # the live loop: counted under the reason (the not-fused kind per sensor), nothing fused
    said = []

    class Bus:
        def diag(self, scope, event, **f):
            said.append(event)

    loop = FusionLoop(site, Bus(), now_ns=lambda: obs.t_ns)
    if reason == "bad_covariance":
        return  # the live loop decodes with Observation.from_json, which refuses these (test below)
    assert loop.place(obs, "lvm/@v1/lab/obs/s1") == []
    loop.reports.flush()
    counter = f"not_fused:{obs.sensor}" if reason == "not_fused" else reason
    assert loop.counters[counter] == 1 and loop.counters["observations"] == 0
    assert said, "the refusal was not reported on the diag key"


def test_the_live_decoder_refuses_a_bad_covariance(site):
    from lvmd.errors import WireError
    with pytest.raises(WireError, match="cov"):
        Observation.from_json(_obs(cov=np.array([[-1e-4]])).to_json())


def test_the_engine_names_what_admission_refuses(site):
    good, bad = _obs(), _obs(sensor="nosuch")
    ep = Epoch(seq=0, group="A", targets=["A"], t_first_ns=good.t_ns, observations=[good, bad])
    (rep,) = fuse_epochs(site, [ep])
    assert rep.problems == [refusal(site, bad).error]
