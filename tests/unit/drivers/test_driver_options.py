"""Declared driver options (drivers.options): types, defaults, unknown keys, checks."""

from __future__ import annotations

import pytest

import drivers
from drivers.options import DEVICE_ID, REQUIRED, Option, OptionError, in_range, one_of, positive, resolve

DECL = (Option("sensor", str, DEVICE_ID, "the sensor"), Option("rate_hz", float, 10.0, "rate", positive),
        Option("node_id", int, 16, "node", in_range(1, 127)), Option("crc", bool, False, "crc"),
        Option("mode", str, "a", "mode", one_of("a", "b")), Option("target", str, REQUIRED, "the target"),
        Option("targets", list, [], "targets"))


def test_defaults_and_types():
    got = resolve(DECL, {"id": "dev", "driver": "x", "transport": "loop://", "target": "A", "rate_hz": 20}, "dev")
    assert got == {"sensor": "dev", "rate_hz": 20.0, "node_id": 16, "crc": False, "mode": "a", "target": "A",
                   "targets": []}
    assert isinstance(got["rate_hz"], float)


@pytest.mark.parametrize("table,key,says", [
    ({}, "target", "required (the target)"),
    ({"target": 5}, "target", "expected a non-empty string, got 5"),
    ({"target": "A", "rate_hz": "fast"}, "rate_hz", "expected a finite number, got 'fast'"),
    ({"target": "A", "rate_hz": -1.0}, "rate_hz", "must be > 0, got -1.0"),
    ({"target": "A", "rate_hz": True}, "rate_hz", "expected a finite number, got True"),
    ({"target": "A", "node_id": 1.5}, "node_id", "expected an integer, got 1.5"),
    ({"target": "A", "node_id": 200}, "node_id", "must be within 1…127, got 200"),
    ({"target": "A", "crc": 1}, "crc", "expected true or false, got 1"),
    ({"target": "A", "mode": "c"}, "mode", "must be one of 'a', 'b', got 'c'"),
    ({"target": "A", "targets": ["x", 3]}, "targets", "expected a list of non-empty strings"),
    ({"target": "A", "traget": "A"}, "traget", "unknown option for this driver"),
])
def test_bad_options_name_the_key(table, key, says):
    with pytest.raises(OptionError) as e:
        resolve(DECL, table, "dev")
    assert e.value.key == key and says in e.value.message


def test_every_registered_driver_declares_its_options():
    for name in drivers.registry():
        cls = drivers.driver_class(name)
        names = [o.name for o in cls.declared_options]
        assert names and len(names) == len(set(names)), name
        assert all(o.help for o in cls.declared_options), name
