"""Pulling a simulated device's cable on a schedule (`lvmd sim --unplug DEV:AT:FOR`): the one
schedule the simulators share, so every family is unplugged and announced the same way."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol


class Pluggable(Protocol):
    def plug(self) -> None: ...
    def unplug(self) -> None: ...


class UnplugSchedule:
    """Events (device, at_s, for_s): at `at_s` (s since the simulator started) the device's
    transport is pulled and `sim/unplugged` is said on the diag key; `for_s` later it is plugged
    again and `sim/replugged` said. `on_unplug(device)` runs as it is pulled (a node that boots
    again, ...). A device may be pulled again after it is back."""

    def __init__(
        self,
        events: list[tuple[str, float, float]],
        ports: Mapping[str, Pluggable],
        on_unplug: Callable[[str], None] | None = None,
    ) -> None:
        unknown = sorted({dev for dev, _, _ in events} - set(ports))
        if unknown:
            raise ValueError(f"--unplug: no simulated device {', '.join(unknown)} (known: {', '.join(sorted(ports))})")
        self.pending = sorted(events, key=lambda e: e[1])
        self.ports = ports
        self.on_unplug = on_unplug
        self.replug: list[tuple[float, str]] = []

    def step(self, t: float, bus: Any = None) -> None:
        """Pull and plug what is due at `t`; `bus` (or None) is told."""
        for dev, at, dur in [e for e in self.pending if e[1] <= t and e[0] not in {d for _, d in self.replug}]:
            self.pending.remove((dev, at, dur))
            t_ns = time.time_ns()  # stamped before: the daemon may see it go at once
            self.ports[dev].unplug()
            if self.on_unplug is not None:
                self.on_unplug(dev)
            self.replug.append((t + dur, dev))
            if bus is not None:
                bus.diag("sim", "unplugged", device=dev, t_ns=t_ns)
        for when, dev in [r for r in self.replug if r[0] <= t]:
            self.replug.remove((when, dev))
            self.ports[dev].plug()
            if bus is not None:
                bus.diag("sim", "replugged", device=dev, t_ns=time.time_ns())
