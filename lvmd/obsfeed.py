"""Every observation of a site from the bus, whichever way its node publishes it (lvmd.batching):
lvm.obs/1 JSON on `obs/<sensor>`, lvm.obsbatch/1 batches on `obsbatch/<device>` and lvm.obsnode/1
samples of batches on `obsnode/<node>`, decoded to
`Observation`s. The helper for any subscriber that wants observations (`lvmd watch`, `lvmd
calibrate --live`, a user's own Python); the fusion loop does the same in its own thread."""

from __future__ import annotations

from collections.abc import Callable

from lvmd import obsnode
from lvmd.errors import WireError
from lvmd.model import Observation
from lvmd.obsbatch import decode
from lvmd.plainobs import PlainReader


def decode_sample(key: str, payload: bytes) -> tuple[list[Observation], list[WireError]]:
    """The observations of one sample on `obs/…` or `obsbatch/…`, and the errors of what was refused
    (a whole sample, or single rows of a batch), each located at `key`."""
    try:
        if "/obsbatch/" in key:
            obs, bad = decode(payload)
            return obs, [e.located(f"{key} row {row}") for row, e in bad]
        if "/obsnode/" in key:
            return _decode_node(key, payload)
        return [Observation.from_json(payload)], []
    except WireError as e:
        return [], [e.located(key)]


def _decode_node(key: str, payload: bytes) -> tuple[list[Observation], list[WireError]]:
    """An lvm.obsnode/1 sample: its batches decoded in order; a refused batch is an error located
    at its part, and the others are still read."""
    out: list[Observation] = []
    errors: list[WireError] = []
    for i, part in enumerate(obsnode.split(payload)):
        where = f"{key} part {i}"
        try:
            obs, bad = decode(part)
        except WireError as e:
            errors.append(e.located(where))
            continue
        out += obs
        errors += [e.located(f"{where} row {row}") for row, e in bad]
    return out, errors


class ObservationFeed:
    """Subscribes to the three keys of a site; `on_obs(list)` gets each sample's observations (in the
    bus's thread), `on_bad(error)` each refusal. lvm.obs/1 on obs/* is read while a publisher
    announces it publishes only that (or always, `plain_obs`; lvmd.plainobs); the lvm.obs/1 copies
    of batched observations (marked by lvmd.bus.COPY) are skipped: each observation arrives once."""

    def __init__(
        self,
        bus,
        on_obs: Callable[[list[Observation]], None],
        on_bad: Callable[[WireError], None] | None = None,
        plain_obs: bool = False,
    ) -> None:
        self.on_obs = on_obs
        self.on_bad = on_bad
        self._subs = [
            bus.subscribe(bus.keys.obsbatch("*"), self._sample),
            bus.subscribe(bus.keys.obsnode("*"), self._sample),
            PlainReader(bus, self._sample, always=plain_obs),
        ]

    def _sample(self, key: str, payload: bytes) -> None:
        obs, bad = decode_sample(key, payload)
        for e in bad:
            if self.on_bad is not None:
                self.on_bad(e)
        if obs:
            self.on_obs(obs)

    def undeclare(self) -> None:
        for s in self._subs:
            s.undeclare()
