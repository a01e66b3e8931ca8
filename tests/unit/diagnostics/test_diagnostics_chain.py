"""The on-line diagnostics chain (book_ch6-8 §5(a)): order, run-time thresholds, false-alarm rates
under H0 against α, warnings vs rejections, Šidák, and exclude-and-resolve."""

from __future__ import annotations

import numpy as np
import pytest

from lvmd.errors import SiteError
from lvmd.fusion.engine import fuse_epochs
from lvmd.fusion.epochs import Epoch
from lvmd.model import Observation
from lvmd.site import parse_site

SIGMA = 0.003
BEACONS = [(x, y, 3.0) for x in (0.0, 1.5, 3.0) for y in (0.0, 1.5, 3.0)][:8]


def _site(**diag):
    sensors = [{"id": f"b{k}", "kind": "distance", "position": list(p), "rotation": [np.pi, 0.0, 0.0],
                "sigma": {"d": SIGMA}, "ultrasound": {"T_C": 21.0}} for k, p in enumerate(BEACONS)]
    return parse_site({"site": {"name": "lab"}, "sensor": sensors, "diagnostics": diag})


def _epochs(rng, n, x=(1.2, 1.4, 1.0), twice=(), outlier=None):
    """n epochs of target A at x; beacons in `twice` measured both ways; `outlier` = (beacon, metres)."""
    eps = []
    for e in range(n):
        obs = []
        for k, p in enumerate(BEACONS):
            for way in (("T>R", "R>T") if k in twice else ("T>R",)):
                d = np.linalg.norm(np.subtract(x, p)) + rng.normal(0, SIGMA)
                if outlier is not None and k == outlier[0]:
                    d += outlier[1]
                obs.append(Observation("lab", f"b{k}", "A", 1_000 + e, len(obs), "distance", {"d": d},
                                       np.array([[SIGMA**2]]), {"direction": way}))
        eps.append(Epoch("A", ("A",), 1_000 + e, obs))
    return eps


def _points(site, eps):
    return [r.points[0] for r in fuse_epochs(site, eps)]


def _rate(points, name):
    return np.mean([not next(c for c in p.checks if c.name == name).passed for p in points])


def _binomial_ok(rate, p, n, z=4.0):
    return abs(rate - p) <= z * np.sqrt(p * (1 - p) / n)


def test_the_checks_come_in_the_books_order_with_thresholds_from_alpha():
    p = _points(_site(alpha=0.01), _epochs(np.random.default_rng(1), 1, twice=(2,)))[0]
    assert [c.name for c in p.checks] == ["observability", "operating_domain", "sensor_physical", "energy", "sigma"]
    energy = p.checks[3]
    from scipy import stats
    assert energy.dof == 9 - 3 and energy.threshold == pytest.approx(stats.chi2.ppf(0.99, 6))
    assert p.checks[2].threshold == pytest.approx(stats.norm.ppf(0.995))


def test_a_link_ranged_twice_the_same_way_is_not_a_two_way_link():
    eps = _epochs(np.random.default_rng(6), 1)
    o = eps[0].observations[0]
    eps[0].observations.append(Observation("lab", o.sensor, "A", o.t_ns, 99, "distance", {"d": o.values["d"] + 0.05},
                                           o.cov, {"direction": "T>R"}))
    p = _points(_site(), eps)[0]
    assert "sensor_physical" not in [c.name for c in p.checks]


def test_false_alarm_rates_under_h0_match_alpha():
    """Correct σ, no blunders: D3 rejects α of the epochs, D5 (two-sided) α, D2 per link α."""
    n = 3000
    pts = _points(_site(alpha=0.05), _epochs(np.random.default_rng(2), n, twice=(0,)))
    assert _binomial_ok(_rate(pts, "energy"), 0.05, n)
    assert _binomial_ok(_rate(pts, "sigma"), 0.05, n)
    assert _binomial_ok(_rate(pts, "sensor_physical"), 0.05, n)
    # D5 is a warning by default: it alone never rejects
    only_sigma = [p for p in pts if [c.name for c in p.checks if not c.passed] == ["sigma"]]
    assert only_sigma and all(p.verdict == "accepted" for p in only_sigma)


@pytest.mark.slow  # a false-alarm rate over many simulated epochs (10 s)
def test_sidak_keeps_the_epoch_false_alarm_rate_at_alpha_over_many_links():
    """Four doubled links: α per link gives 1 − 0.95⁴ = 18.5 % epoch alarms (the book's rule);
    Šidák brings it back to 5 % (book_ch6-8 §1 remark 3)."""
    n = 3000
    twice = (0, 1, 2, 3)
    book = _points(_site(), _epochs(np.random.default_rng(3), n, twice=twice))
    sidak = _points(_site(per_link_alpha="sidak"), _epochs(np.random.default_rng(3), n, twice=twice))
    assert _binomial_ok(_rate(book, "sensor_physical"), 1 - 0.95**4, n)
    assert _binomial_ok(_rate(sidak, "sensor_physical"), 0.05, n)


def test_a_blunder_is_rejected_and_named_and_exclude_and_resolve_degrades_instead():
    eps = _epochs(np.random.default_rng(4), 50, outlier=(5, 20 * SIGMA))
    plain = _points(_site(), eps)
    assert all(p.verdict == "rejected" for p in plain)
    assert all(next(c for c in p.checks if c.name == "energy").offending == ["b5"] for p in plain)
    fixed = _points(_site(exclude_and_resolve=True), eps)
    degraded = [p for p in fixed if p.verdict == "degraded"]
    assert len(degraded) >= 45                      # a re-solve can still fail at α = 5 %
    for p in degraded:
        ex = next(c for c in p.checks if c.name == "excluded")
        assert ex.offending == ["b5"] and "energy" in ex.detail
        assert "b5" not in p.sensors and p.n_obs == 7
        assert np.linalg.norm(p.x - np.array([1.2, 1.4, 1.0])) < 10 * SIGMA


def test_exclude_and_resolve_is_refused_in_book_mode():
    with pytest.raises(SiteError, match="exclude_and_resolve"):
        _site(exclude_and_resolve=True, dof_mode="book")


def test_outside_the_ultrasound_cone_is_a_warning_or_a_rejection_as_configured():
    # a target 6.5 m away sideways: beyond the 6 m range and far off the beacons' axes
    x = (7.5, 1.4, 2.5)
    warn = _points(_site(), _epochs(np.random.default_rng(5), 20, x=x))
    for p in warn:
        c = next(c for c in p.checks if c.name == "operating_domain")
        assert not c.passed and "warning only" in c.detail and len(c.offending) >= 1
    assert any(p.verdict == "accepted" for p in warn)
    strict = _points(_site(domain="reject"), _epochs(np.random.default_rng(5), 20, x=x))
    assert all(p.verdict == "rejected" for p in strict)
    inside = _points(_site(domain="reject"), _epochs(np.random.default_rng(5), 20))
    assert all(next(c for c in p.checks if c.name == "operating_domain").passed for p in inside)
