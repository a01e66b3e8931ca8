"""Device clock → site time: offset and drift from the lower envelope of (device, host) pairs,
and clock jumps detected rather than trusted (DESIGN.md §11)."""

from __future__ import annotations

import numpy as np

from lvmd.clocks import ClockModel


def _readings(rng, seconds=60.0, rate=100.0, offset=1234.5, drift=50e-6, lat_min=1e-3, lat_mean=2e-3):
    T = np.arange(0.0, seconds, 1.0 / rate)
    t_dev = offset + (1.0 + drift) * T
    host = T + lat_min + rng.exponential(lat_mean, len(T))
    return T, t_dev, (host * 1e9).astype(np.int64)


def test_offset_and_drift_from_the_lower_envelope():
    rng = np.random.default_rng(1)
    T, t_dev, host = _readings(rng)
    m = ClockModel()
    for a, b in zip(t_dev, host):
        assert m.add(float(a), int(b)) is None
    # host = T + 1 ms (the fixed part of the latency cannot be told from an offset) ⇒ the model maps
    # t_dev to T + 1 ms; the rate: dT/dt_dev = 1/(1 + 50 ppm) ⇒ drift ≈ −50 ppm
    assert abs(m.drift - (1 / (1 + 50e-6) - 1)) < 2e-6
    for k in (1000, 4000, 5900):
        pred, u = m.to_site_ns(float(t_dev[k]))
        err = pred / 1e9 - (T[k] + 1e-3)
        assert abs(err) < 100e-6 and 0 < u < 1e-3


def test_clock_jumps_are_detected_and_the_model_restarts():
    rng = np.random.default_rng(2)
    T, t_dev, host = _readings(rng, seconds=20.0)
    m = ClockModel()
    events = []
    for k, (a, b) in enumerate(zip(t_dev, host)):
        if k >= 1000:
            a = a - 5.0           # the device reset its clock by 5 s at k = 1000
        if k >= 1500:
            a = a + 7.0           # and stepped forward by 7 s at k = 1500
        events.append(m.add(float(a), int(b)))
    assert events[1000] == "jump" and events[1500] == "jump" and m.jumps == 2
    assert sum(e == "jump" for e in events) == 2
    pred, _ = m.to_site_ns(float(t_dev[1999] + 2.0))
    assert abs(pred / 1e9 - (T[1999] + 1e-3)) < 1e-3        # the new line, not the old one
