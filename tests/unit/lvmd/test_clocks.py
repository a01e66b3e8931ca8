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


def test_device_clock_unwraps_a_32_bit_millisecond_counter():
    from lvmd.clocks import DeviceClock
    rng = np.random.default_rng(3)
    c = DeviceClock(1e-3, 1 << 32)
    start_ms = (1 << 32) - 20_000           # 20 s before the counter wraps
    T = np.arange(0.0, 60.0, 0.01)
    host = ((T + 1e-3 + rng.exponential(1e-3, len(T))) * 1e9).astype(np.int64)
    raw = (start_ms + np.round(T * 1000)).astype(np.int64) % (1 << 32)
    errs = []
    for k, (r, h) in enumerate(zip(raw, host)):
        assert c.sample(int(r), int(h)) == []
        ns = c.site_ns(int(r))
        if k > 300:
            errs.append(ns / 1e9 - (T[k] + 1e-3))
    assert np.max(np.abs(errs)) < 2e-3       # 1 ms counter resolution, no 4.3·10⁶ s step at the wrap
    assert c.state()["synced"] and c.state()["jumps"] == 0


def test_device_clock_stall_is_reported_and_not_trusted_then_resynchronised():
    from lvmd.clocks import DeviceClock
    c = DeviceClock(1e-3, 1 << 32, stall_s=1.0)
    events = []
    t_dev = 5000
    for k in range(1000):                     # 10 s at 100 Hz: frozen from 4 s to 6 s
        host = int((k * 0.01 + 0.002) * 1e9)
        if not (400 <= k < 600):
            t_dev += 10
        events.append((k, c.sample(t_dev, host), c.site_ns(t_dev)))
    stall = [k for k, ev, _ in events if "stall" in ev]
    assert stall and 500 <= stall[0] <= 505          # said once after 1 s without a tick
    assert all(ns is None for k, _, ns in events if stall[0] <= k < 600)
    after = [ev for k, ev, _ in events if k >= 600]
    assert any("resumed" in ev for ev in after) and any("jump" in ev for ev in after)
    k, _, ns = events[-1]
    assert ns is not None and abs(ns / 1e9 - (k * 0.01 + 0.002)) < 2e-3   # synchronised again


class _Bus:
    """Just enough of lvmd.bus.Bus for a DeviceSupervisor."""

    def __init__(self):
        from lvmd.bus import Keys
        self.keys = Keys("lab")
        self.put_log, self.diags = [], []

    def put(self, key, payload):
        self.put_log.append((key, payload))

    def put_json(self, key, obj):
        self.put_log.append((key, obj))

    def diag(self, scope, event, **fields):
        self.diags.append((scope, event, fields))

    def alive_token(self, name):
        return None

    def matching(self, key):  # obs_wire "auto": nobody subscribes to the lvm.obs/1 copies here
        from types import SimpleNamespace
        return SimpleNamespace(on=False, undeclare=lambda: None)


def test_supervisor_stamps_observations_with_site_time_and_reports_jumps(tmp_path):
    """A Cricket listener whose TS counter runs 80 ppm fast and resets once: observations get the
    site time of their measurement (not their arrival), and the reset is a diag event."""
    import tomllib

    from lvmd.model import Observation
    from lvmd.site import parse_site
    from lvmd.supervisor import DeviceSupervisor
    site = parse_site(tomllib.loads("""
[site]
name = "lab"
[[sensor]]
id = "b1"
kind = "distance"
position = [0.0, 0.0, 3.0]
sigma = { d = 0.003 }
[[device]]
id = "L1"
driver = "cricket"
transport = "/dev/null"
target = "A"
"""), "site.toml")
    bus = _Bus()
    sup = DeviceSupervisor(site.devices["L1"], site, bus)
    rng = np.random.default_rng(4)
    errs = []
    for k in range(3000):                          # 30 s at 100 Hz
        T = 1_765_580_000.0 + k * 0.01             # measurement time, site base
        ts = int(round((123.0 + (1 + 80e-6) * (k * 0.01)) * 1000)) % (1 << 32)
        if k >= 2000:
            ts = int(round((k - 2000) * 0.01 * 1000))   # the listener rebooted
        host = int((T + 0.004 + rng.exponential(0.002)) * 1e9)
        o = Observation("lab", "b1", "A", host, k, "distance", {"d": 1.0}, np.array([[1e-6]]), {},
                        t_device=ts, t_host_ns=host)
        sup.observation(o)
        if 300 < k < 2000 or k > 2300:
            assert "clock_unsynced" not in o.flags
            errs.append(o.t_ns / 1e9 - (T + 0.004))
    assert np.max(np.abs(errs)) < 2.5e-3            # vs up to 4 ms + Exp(2 ms) for arrival time
    assert [e for _, e, _ in bus.diags if e.startswith("clock_")] == ["clock_jump"]
    assert sup.status()["clock"]["jumps"] == 1
