"""Device drivers: one module per family, registered under the `lvmd.drivers` entry point."""

from __future__ import annotations

from importlib.metadata import entry_points

#: Drivers shipped with lvmd, so a source checkout works without installed entry points.
BUILTIN = {
    "cricket": "drivers.cricket:CricketDriver",
    "geocom": "drivers.geocom:GeoComDriver",
    "emscon": "drivers.emscon:EmsconDriver",
    "cia410": "drivers.cia410:CiA410Driver",
    "mm7": "drivers.mm7:MM7Driver",
    "rlat-can": "drivers.rlat_can:RlatCanDriver",
    "wiimote": "drivers.wiimote:WiimoteDriver",
    "pixart-serial": "drivers.pixart_serial:PixartSerialDriver",
}


def _load(spec: str):
    mod, _, attr = spec.partition(":")
    module = __import__(mod, fromlist=[attr])
    return getattr(module, attr)


def registry(group: str = "lvmd.drivers", builtin: dict[str, str] = BUILTIN) -> dict[str, str]:
    """name -> "module:Class" for every registered plugin (entry points override nothing built in)."""
    found = dict(builtin)
    for ep in entry_points(group=group):
        found.setdefault(ep.name, ep.value)
    return found


def driver_class(name: str):
    spec = registry().get(name)
    if spec is None:
        raise KeyError(f"no driver named {name!r}; known: {', '.join(sorted(registry()))}")
    return _load(spec)
