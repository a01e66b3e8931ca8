"""R-LAT receiver over CAN (docs/protocols/rlat-can.md): frame vectors, fuzzing, transmitter
identification by period, honest angles, and the whole chain to a fused probe tip."""

from __future__ import annotations

import can
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.rlat_can import RlatCanDriver, decode_pulse
from lvmd.site import parse_site
from sims.rlat import default_network, site_document
from tests.support.links import RecordingLink


def test_pulse_frame_vector():
    # diode 1, fan (kind 1), sequence 9; width 48 ticks (2 µs); timestamp 0x0102030405 ticks
    ev = decode_pulse(bytes([0x95, 0x30, 0x00, 0x05, 0x04, 0x03, 0x02, 0x01]))
    assert (ev.diode, ev.kind, ev.seq, ev.width_ticks, ev.ticks) == (1, 1, 9, 48, 0x0102030405)


def _site():
    return parse_site(site_document(default_network(), "socketcand://127.0.0.1:1/can0", "tcp/127.0.0.1:1"))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8)), max_size=40))
def test_fuzz_handler(frames):
    site = _site()
    link = RecordingLink()
    drv = RlatCanDriver(site.devices["rlat-1"], site, link)
    for cid, data in frames:
        try:
            drv.handle(can.Message(arbitration_id=cid, data=data, is_extended_id=False), 1)
        except ValueError:
            pass  # counted and reported by the CAN loop
    assert all(np.all(np.isfinite(o.cov)) for o in link.obs)


def _replay(events, early: bool):
    """Feed the simulator's pulse frames to a driver; (observations, the kind of the frame that
    published each one, that frame's simulator time)."""
    from sims.rlat import RlatSimulator

    site = _site()
    link = RecordingLink()
    drv = RlatCanDriver(site.devices["rlat-1"], site, link)
    if not early:  # the end-of-revolution path alone, as before early publication
        drv._decide_psi = lambda lock: float("inf")
    sim = RlatSimulator(default_network(seed=3), server=None)
    by, at = [], []
    for t, diode, kind in events:
        n = len(link.obs)
        msg = can.Message(arbitration_id=0x301, data=sim.frame(t, diode, kind), is_extended_id=False)
        drv.handle(msg, int((t + 10.0) * 1e9))
        by += [kind] * (len(link.obs) - n)
        at += [t] * (len(link.obs) - n)
    return link.obs, by, at


def test_a_locked_revolution_is_published_once_its_fans_are_decided():
    """Early publication (docs/protocols/rlat-can.md step 3): the same revolutions and fan hits as
    the end-of-revolution path, published at a fan frame rather than at the next strobe, with
    angles that differ only by the period estimate."""
    events = default_network(seed=3).events(0.0, 2.0)
    early, by, at = _replay(events, early=True)
    late, by_late, at_late = _replay(events, early=False)

    def key(o):
        return (o.sensor, o.target, o.raw["t_fan1_s"], o.raw["t_fan2_s"])

    # the last revolution of a transmitter and diode has no strobe after it in the stream (which
    # ends at 2 s): only early publication gives it
    ended = [o for o in early if o.raw["t_strobe_s"] - 1234.5 + o.raw["period_s"] < 2.0]
    assert len(late) > 300  # 4 transmitters × 2 diodes × 50 Hz × 2 s, less the locking
    assert sorted(map(key, ended)) == sorted(map(key, late))
    assert len(early) - len(ended) <= 8
    assert set(by_late) == {0}  # before: every observation waited for its revolution's end strobe
    assert by.count(1) > 0.5 * len(early)  # now: most go out at a fan frame, the others at a strobe
    # never later than the end of the revolution, and sooner for nearly all
    when_late = {key(o): t for o, t in zip(late, at_late, strict=True)}
    sooner = 0
    for o, t in zip(early, at, strict=True):
        if key(o) in when_late:
            assert t <= when_late[key(o)]
            sooner += t < when_late[key(o)]
    # the rest had no other pulse or strobe on their diode between the second fan and their own
    # end strobe, which then decides them (8 % here)
    assert sooner > 0.9 * len(late)
    # The period is the one tracked up to the revolution's strobe instead of that plus a tenth of
    # the revolution's own measured period. That tenth is 0.1·(T_meas − T̂), T_meas jittering by
    # √2·30 ns: |ΔT| < 0.1·4·42 ns ≈ 17 ns at 4σ, so |Δθ| ≤ 2π·ΔT/T ≈ 5 µrad, under half the
    # ≈ 13 µrad σ of an angle from two 30 ns edges. Half a σ bounds every difference.
    late_by_key = {key(o): o for o in late}
    for o in ended:
        ref = late_by_key[key(o)]
        sd = np.sqrt(np.diag(ref.cov))
        for k, name in enumerate(("theta", "phi")):
            assert abs(o.values[name] - ref.values[name]) < 0.5 * sd[k], (
                name,
                o.values[name] - ref.values[name],
                sd[k],
            )


def test_a_window_at_either_end_of_the_revolution_waits_for_the_strobe():
    """A locked ψ within `track_deg` of 2π (or 0): a pulse just after the next strobe could not be
    nearer, but one at the other end of the revolution could, so that revolution is decided by its
    strobe, as before. Otherwise it is decided once the head passes the later locked ψ."""
    site = _site()
    drv = RlatCanDriver(site.devices["rlat-1"], site, RecordingLink())
    w = drv.track_rad
    assert drv._decide_psi(None) == float("inf")
    assert drv._decide_psi((1.0, 2 * np.pi - 0.5 * w)) == float("inf")
    assert drv._decide_psi((0.5 * w, 3.0)) == float("inf")
    assert drv._decide_psi((4.0, 1.0)) == 4.0
    assert drv._decide_psi((w, 2 * np.pi - w)) == 2 * np.pi - w
