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
    _block: tuple[float, float] | None = None      # (t_dev, host − dev) of the current block's minimum
    _block_start: float | None = None
    _fit: tuple[float, float, float, np.ndarray] | None = None   # t0, drift, rms, cov of (t0, drift)
    _last_dev: float | None = None
    jumps: int = 0

    def __post_init__(self) -> None:
        self._minima = deque(maxlen=self.n_blocks)

    def add(self, t_dev: float, t_host_ns: int) -> str | None:
        """Feed one reading; returns "jump" when the clock jumped (the model restarts)."""
        host = t_host_ns / 1e9
        event = None
        if self._last_dev is not None and t_dev < self._last_dev:
            event = "jump"
        elif self._fit is not None and abs(host - self.predict_s(t_dev)) > self.jump_s + 0.5:
            event = "jump"     # far off the line: not latency (latency is < 0.5 s here)
        elif self._fit is not None and host - self.predict_s(t_dev) < -self.jump_s:
            event = "jump"     # earlier than the lower envelope allows: the device clock moved forward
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
        elif diff < self._block[1]:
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
        if self._fit is None:
            raise ValueError("clock model has no estimate yet")
        t0, drift, _, _ = self._fit
        return t_dev + t0 + drift * t_dev

    def to_site_ns(self, t_dev: float) -> tuple[int, float]:
        """Site time (ns) of a device time stamp and its standard uncertainty (s)."""
        t0, drift, rms, cov = self._fit
        tm = getattr(self, "_tm", 0.0)
        g = np.array([1.0, t_dev - tm])
        u = float(np.sqrt(g @ cov @ g + rms**2))
        return int(round(self.predict_s(t_dev) * 1e9)), u
