"""Error types that name where bad input came from (file/key, line, field) and what is wrong."""

from __future__ import annotations


class LvmdError(Exception):
    """Base class of every error lvmd reports to a user."""


class WireError(LvmdError, ValueError):
    """A sample or JSONL line that does not follow `lvm.obs/1` / `lvm.point/1`.

    `where` names the source (a zenoh key, "stdin:12"), `field` the offending field.
    """

    def __init__(self, field: str, message: str, where: str = "") -> None:
        self.field = field
        self.message = message
        self.where = where
        prefix = f"{where}: " if where else ""
        super().__init__(f"{prefix}field '{field}': {message}")

    def located(self, where: str) -> WireError:
        """The same error, attributed to a source."""
        return WireError(self.field, self.message, where)


class SiteError(LvmdError, ValueError):
    """A site file that cannot be used; the message names the file and the key."""

    def __init__(self, source: str, key: str, message: str) -> None:
        self.source = source
        self.key = key
        super().__init__(f"{source}: {key}: {message}")


class BusError(LvmdError, RuntimeError):
    """The zenoh session cannot be opened (no router at the endpoint, refused credentials, TLS)."""


class UsageError(LvmdError, ValueError):
    """A command-line value that cannot be used (an unknown scenario, a file where a directory is needed)."""
