"""A site as the daemon and the verbs use it: parsed (`lvmd.site`) and its devices checked against
their drivers (`drivers.options`), so every problem is one `SiteError` before anything starts.

`lvmd.site` knows the file and not the drivers (drivers import it); this module joins the two.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from drivers import driver_class, registry
from drivers.options import OptionError
from lvmd.errors import SiteError
from lvmd.site import Site
from lvmd.site import load_site as _parse_file
from lvmd.site import site_from_document as _parse_document


class _NullLink:
    """A DeviceLink for constructing a driver to check its configuration; it never runs."""

    def observation(self, obs) -> None: ...
    def diag(self, event: str, **fields: Any) -> None: ...
    def connected(self, up: bool, reason: str = "") -> None: ...
    def count(self, counter: str, n: int = 1) -> None: ...


def check_devices(site: Site) -> Site:
    """Every device's driver exists and accepts its options and the site's sensor tables: the
    driver is constructed once (constructors read and check their configuration, no I/O)."""
    for dev in site.devices.values():
        where = dev.where or f"device (id={dev.id!r})"
        try:
            cls = driver_class(dev.driver)
        except KeyError:
            raise SiteError(
                site.source,
                f"{where}.driver",
                f"no driver named {dev.driver!r} (known: {', '.join(sorted(registry()))})",
            ) from None
        except Exception as e:  # a plugin that fails to import is this site's problem here
            raise SiteError(site.source, f"{where}.driver", f"driver {dev.driver!r} cannot be loaded: {e}") from None
        try:
            cls(dev, site, _NullLink())
        except OptionError as e:
            raise SiteError(site.source, f"{where}.{e.key}", e.message) from None
        except (ValueError, KeyError, TypeError) as e:
            raise SiteError(site.source, where, f"driver {dev.driver!r}: {e}") from None
    return site


def load_site(path: str | Path) -> Site:
    """Read, validate and check a site file (`lvmd.site.load_site` + `check_devices`)."""
    return check_devices(_parse_file(path))


def site_from_document(doc: Any, source: str) -> Site:
    """A checked site from the config queryable's document."""
    return check_devices(_parse_document(doc, source))
