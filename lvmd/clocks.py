"""A device clock mapped to the site time base (DESIGN.md §11): offset and drift with uncertainty.

Each reading pairs the device's time stamp t_dev (s) with the host time it arrived t_host (ns).
Transport latency is positive and skewed, so the mapping follows the lower envelope: the
readings are grouped in blocks of `block_s`, the reading with the least host − device difference
of each block is kept (the least-delayed one), and a straight line t_host = t0 + (1 + drift)·t_dev
is fitted by least squares to the last `n_blocks` minima. Its uncertainty is the standard error of
the prediction at t_dev, plus the scatter of the minima about the line.

A reading more than `jump_s` from the prediction, or a device time that goes backwards, is a clock
jump (a reset, a wrap not unwrapped, a stall then a burst): the model says so and starts again
instead of trusting the old line.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np


@dataclass
class ClockModel:
    block_s: float = 1.0
    n_blocks: int = 30
    jump_s: float = 0.05
    _minima: deque = field(default_factory=lambda: deque(maxlen=30))
    _block: tuple[float, float] | None = None  # (t_dev, host − dev) of the current block's minimum
    _block_start: float | None = None
    _fit: tuple[float, float, float, np.ndarray] | None = None  # t0, drift, rms, cov of (t0, drift)
    _last_dev: float | None = None
    #: Host time (ns) of the first reading: host times are kept as seconds after it, so a double
    #: holds them to well under a nanosecond (1.7·10⁹ s since 1970 would keep only ~240 ns).
    _base_ns: int | None = None
    jumps: int = 0
    #: Blocks before the line is trusted enough to call a departure from it a jump.
    warmup_blocks: int = 5
    rebases: int = 0

    def __post_init__(self) -> None:
        self._minima = deque(maxlen=self.n_blocks)

    def add(self, t_dev: float, t_host_ns: int) -> str | None:
        """Feed one reading; returns "jump" when the clock jumped (the model restarts)."""
        if self._base_ns is None:
            self._base_ns = int(t_host_ns)
        host = (int(t_host_ns) - self._base_ns) / 1e9
        event = None
        if self._last_dev is not None and t_dev < self._last_dev:
            event = "jump"
        elif self._fit is not None and abs(host - self.predict_s(t_dev)) > self.jump_s + 0.5:
            event = "jump"  # far off the line: not latency (latency is < 0.5 s here)
        elif self._fit is not None and host - self.predict_s(t_dev) < -self.jump_s:
            # earlier than the lower envelope allows: the device clock moved forward, or, while the
            # line is young, its first blocks were delayed (a start-up backlog): then start again
            # quietly
            event = "jump" if len(self._minima) >= self.warmup_blocks else "rebase"
        if event == "rebase":
            event = None
            self.rebases += 1
            self._minima.clear()
            self._block = self._block_start = self._fit = None
        if event:
            self.jumps += 1
            self._minima.clear()
            self._block = self._block_start = self._fit = None
        self._last_dev = t_dev
        diff = host - t_dev
        if self._block_start is None or t_dev - self._block_start >= self.block_s:
            if self._block is not None:
                self._minima.append(self._block)
                self._refit()
            self._block_start, self._block = t_dev, (t_dev, diff)
        elif self._block is None or diff < self._block[1]:
            self._block = (t_dev, diff)
        return event

    def _refit(self) -> None:
        if len(self._minima) < 2:
            d0 = self._minima[-1]
            self._fit = (d0[1], 0.0, 0.0, np.diag([1e-6, 1e-6]))
            return
        t = np.array([m[0] for m in self._minima])
        y = np.array([m[1] for m in self._minima])
        tm = t.mean()
        A = np.column_stack([np.ones_like(t), t - tm])
        coef, *_ = np.linalg.lstsq(A, y, rcond=None)
        r = y - A @ coef
        dof = max(len(t) - 2, 1)
        s2 = float(r @ r / dof)
        cov = s2 * np.linalg.inv(A.T @ A)
        # store t0 at t = 0 of the device clock: y = c0 + c1 (t − tm)
        self._fit = (coef[0] - coef[1] * tm, coef[1], np.sqrt(s2), cov)
        self._tm = tm

    @property
    def ready(self) -> bool:
        return self._fit is not None

    @property
    def drift(self) -> float:
        """Device rate error: host seconds per device second − 1."""
        return self._fit[1] if self._fit else 0.0

    def predict_s(self, t_dev: float) -> float:
        """Host time of device time `t_dev`, in seconds after the first reading's host time."""
        if self._fit is None:
            raise ValueError("clock model has no estimate yet")
        t0, drift, _, _ = self._fit
        return t_dev + t0 + drift * t_dev

    def to_site_ns(self, t_dev: float) -> tuple[int, float]:
        """Site time (ns) of a device time stamp and its standard uncertainty (s)."""
        if self._fit is None or self._base_ns is None:
            raise ValueError("clock model has no estimate yet")
        _t0, _drift, rms, cov = self._fit
        tm = getattr(self, "_tm", 0.0)
        g = np.array([1.0, t_dev - tm])
        u = float(np.sqrt(g @ cov @ g + rms**2))
        return self._base_ns + round(self.predict_s(t_dev) * 1e9), u


class DeviceClock:
    """One device's clock on line: unwraps its counter, feeds a `ClockModel`, stamps observations
    with site time, and reports jumps and stalls (issue 5, DESIGN.md §11).

    `tick_s` is the length of one `t_device` unit; `wrap` the counter's modulus in units (None when
    it does not wrap). Until the model has two blocks of readings an observation keeps its host
    time and is flagged `clock_unsynced`; after a jump it is re-synchronised the same way.
    """

    def __init__(
        self, tick_s: float, wrap: int | None = None, stall_s: float = 1.0, model: ClockModel | None = None
    ) -> None:
        self.tick_s = tick_s
        self.wrap = wrap
        self.stall_s = stall_s
        self.model = model or ClockModel()
        self.stalls = 0
        self._last_raw: float | None = None
        self._wraps = 0
        self._last_change: tuple[float, int] | None = None  # (device s, host ns) when it last moved
        self._stalled = False
        self.last_u_s: float | None = None

    def _seconds(self, raw: float) -> float:
        if self.wrap is not None and self._last_raw is not None and raw < self._last_raw - self.wrap / 2:
            self._wraps += 1
        self._last_raw = raw
        return (raw + self._wraps * (self.wrap or 0)) * self.tick_s

    def sample(self, t_device: float, t_host_ns: int) -> list[str]:
        """Feed one (device time, host arrival time) pair; returns events: "jump", "stall",
        "resumed"."""
        t = self._seconds(t_device)
        events: list[str] = []
        if self._last_change is not None and t == self._last_change[0]:
            if not self._stalled and t_host_ns - self._last_change[1] > self.stall_s * 1e9:
                self._stalled = True
                self.stalls += 1
                events.append("stall")
            return events  # a frozen counter says nothing new about offset or drift
        if self._stalled:
            self._stalled = False
            events.append("resumed")
        self._last_change = (t, t_host_ns)
        if self.model.add(t, t_host_ns) == "jump":
            events.append("jump")
        return events

    def site_ns(self, t_device: float) -> int | None:
        """Site time of a device time stamp, None until synchronised (or while stalled)."""
        if not self.model.ready or self._stalled:
            return None
        t = (t_device + self._wraps * (self.wrap or 0)) * self.tick_s
        if self.wrap is not None and self._last_raw is not None and t_device > self._last_raw + self.wrap / 2:
            t -= self.wrap * self.tick_s  # a stamp from just before the last wrap
        ns, self.last_u_s = self.model.to_site_ns(t)
        return ns

    def state(self) -> dict:
        """For the device's status sample."""
        m = self.model
        return {
            "synced": m.ready and not self._stalled,
            "drift_ppm": round(m.drift * 1e6, 3) if m.ready else None,
            "u_s": self.last_u_s,
            "jumps": m.jumps,
            "stalls": self.stalls,
        }


def stamp(clock: DeviceClock | None, obs, feed: bool = True) -> list[str]:
    """Give `obs` its site time from its `t_device` (feeding the clock first when `feed`); returns
    the clock's events. Observations without a device time keep their host time."""
    if clock is None or obs.t_device is None:
        return []
    host = obs.t_host_ns if obs.t_host_ns is not None else obs.t_ns
    events = clock.sample(float(obs.t_device), host) if feed else []
    ns = clock.site_ns(float(obs.t_device))
    if ns is None:
        obs.flags.append("clock_unsynced")
    else:
        obs.t_ns = ns
    return events


CLOCK_EVENTS = {
    "jump": "device clock jumped: re-synchronising (observations keep host time until then)",
    "stall": "device clock has not advanced for {stall_s} s: not trusted",
    "resumed": "device clock advancing again: re-synchronising",
}


class DeviceTime:
    """What a device's link does to each observation before it leaves: site time from the device
    clock the driver class declares (`clock_tick_s`, `clock_wrap`, `clock_fed_by_driver`), and the
    device named in `raw` (whose `seq` it is). One implementation for the daemon's supervisor and a
    replay, so a replay stamps exactly as the live run did."""

    def __init__(self, driver_cls, device_id: str) -> None:
        self.device_id = device_id
        self.clock = DeviceClock(driver_cls.clock_tick_s, driver_cls.clock_wrap) if driver_cls.clock_tick_s else None
        self.fed_by_driver = bool(driver_cls.clock_fed_by_driver)

    def observation(self, obs) -> list[str]:
        events = stamp(self.clock, obs, feed=not self.fed_by_driver)
        if isinstance(obs.raw, dict):
            obs.raw.setdefault("device", self.device_id)  # whose `seq` this is (gaps are losses)
        return events

    def sample(self, t_device: float, t_host_ns: int) -> list[str]:
        return self.clock.sample(t_device, t_host_ns) if self.clock is not None else []

    def why(self, event: str) -> str:
        return CLOCK_EVENTS[event].format(stall_s=self.clock.stall_s if self.clock else "?")

    def state(self) -> dict | None:
        return self.clock.state() if self.clock is not None else None
