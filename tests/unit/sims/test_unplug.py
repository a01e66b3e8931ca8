"""The simulators' shared unplug schedule (sims.unplug): pulled at AT, plugged FOR s later, said on the bus."""

from __future__ import annotations

import pytest

from sims.unplug import UnplugSchedule


class Port:
    def __init__(self):
        self.plugged, self.log = True, []

    def plug(self):
        self.plugged = True
        self.log.append("plug")

    def unplug(self):
        self.plugged = False
        self.log.append("unplug")


class Bus:
    def __init__(self):
        self.said = []

    def diag(self, scope, event, **f):
        self.said.append((event, f["device"]))


def test_a_device_is_pulled_and_plugged_again_on_time():
    a, b = Port(), Port()
    booted = []
    s = UnplugSchedule([("a", 1.0, 0.5), ("b", 1.2, 2.0), ("a", 3.0, 0.1)], {"a": a, "b": b}, on_unplug=booted.append)
    bus = Bus()
    timeline = {}
    for k in range(0, 400):
        t = k * 0.01
        s.step(t, bus)
        timeline[round(t, 2)] = (a.plugged, b.plugged)
    assert timeline[0.99] == (True, True) and timeline[1.0] == (False, True)
    assert timeline[1.2] == (False, False) and timeline[1.5] == (True, False)
    assert timeline[3.0] == (False, False) and timeline[3.15] == (True, False) and timeline[3.25] == (True, True)
    assert booted == ["a", "b", "a"]
    assert bus.said == [("unplugged", "a"), ("unplugged", "b"), ("replugged", "a"),
                        ("unplugged", "a"), ("replugged", "a"), ("replugged", "b")]


def test_a_second_pull_waits_until_the_device_is_back():
    a = Port()
    s = UnplugSchedule([("a", 1.0, 1.0), ("a", 1.5, 1.0)], {"a": a})
    for k in range(0, 400):
        s.step(k * 0.01)
    assert a.log == ["unplug", "plug", "unplug", "plug"]


def test_an_unknown_device_is_refused_by_name():
    with pytest.raises(ValueError, match="no simulated device nosuch"):
        UnplugSchedule([("nosuch", 1.0, 1.0)], {"a": Port()})
