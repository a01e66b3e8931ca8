"""Issue 15 item 5: one plugin registry, the entry points of pyproject.toml."""

from __future__ import annotations

import pytest

from lvmd import plugins


@pytest.mark.parametrize("group", plugins.GROUPS)
def test_the_installed_entry_points_are_the_pyproject_tables(group):
    """What an installed lvmd reads from its metadata is the list a source tree reads itself."""
    declared = plugins._from_pyproject(group)
    assert declared and plugins.registry(group) == declared


def test_every_registered_plugin_loads_and_has_a_simulator():
    drivers, sims = plugins.registry("lvmd.drivers"), plugins.registry("lvmd.sims")
    assert set(drivers) == set(sims)          # a simulator per driver (guide: "one per driver")
    for name in drivers:
        cls = plugins.load("lvmd.drivers", name)
        assert cls.__name__ == drivers[name].split(":")[1]
        assert plugins.load("lvmd.sims", name) is not None


def test_an_unknown_name_says_which_exist():
    with pytest.raises(KeyError, match=r"no driver named 'nosuch'; known: cia410, cricket"):
        plugins.load("lvmd.drivers", "nosuch")
    with pytest.raises(ValueError, match="unknown plugin group"):
        plugins.registry("lvmd.other")
