"""The GeoCOM simulator's site document turned into an emScon one (one laser tracker on TCP)."""

from __future__ import annotations


def as_emscon(doc: dict, **options) -> None:
    """A GeoCom site document's device made an emScon one (the GeoCom-only options are refused)."""
    dev = doc["device"][0]
    for geocom_only in ("crc", "program", "full", "baudrate", "coordinates_every"):
        dev.pop(geocom_only, None)
    dev.update(driver="emscon", **options)
