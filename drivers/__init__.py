"""Device drivers: one module per family, registered under the `lvmd.drivers` entry point
(pyproject.toml; lvmd.plugins reads the one list)."""

from __future__ import annotations

from lvmd import plugins


def registry() -> dict[str, str]:
    """name → "module:Class" of every registered driver."""
    return plugins.registry("lvmd.drivers")


def driver_class(name: str):
    """The driver class registered as `name` (KeyError naming the known drivers if none)."""
    return plugins.load("lvmd.drivers", name)
