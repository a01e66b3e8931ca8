"""Time left from the work each item costs, not from an average over items (issue 16 §6).

A long verb knows the size of each item before it runs it (a design configuration: its
repositionings and its devices). `WorkEstimate` fits the seconds each finished item took as
t = a + b·size by least squares (the constant a is the per-item overhead: process start, the
repositionings' fixed cost), and plays the remaining items out on the `workers` with those
predicted durations, the running ones counted from when they started. Until the finished items
span a factor of 3 in size it assumes t ∝ size.
"""

from __future__ import annotations

import numpy as np

#: The per-item constant is fitted only once finished items span this factor in size: from a
#: narrower range the intercept is mostly noise, and extrapolated to many small items it is wrong.
SPAN_FOR_INTERCEPT = 3.0


class WorkEstimate:
    """Items run in the order of `sizes` (a dict: item → size) on `workers`, each taken by the first
    worker that is free, as a process pool does; `now` is seconds since the first started."""

    def __init__(self, sizes: dict[int, float], workers: int = 1) -> None:
        self.sizes = dict(sizes)
        self.order = list(sizes)
        self.workers = max(1, workers)
        self._done: dict[int, float] = {}
        self._started: dict[int, float] = dict.fromkeys(self.order[: self.workers], 0.0)
        self._next = min(self.workers, len(self.order))

    def done(self, item: int, seconds: float, now: float | None = None) -> None:
        """Item `item` finished after `seconds` of its worker's time; the next item starts now."""
        self._done[item] = seconds
        if self._next < len(self.order):
            self._started[self.order[self._next]] = now if now is not None else 0.0
            self._next += 1

    def model(self) -> tuple[float, float]:
        """(a, b) of t = a + b·size from the finished items."""
        x = np.array([self.sizes[k] for k in self._done], float)
        t = np.array(list(self._done.values()), float)
        if len(x) == 0:
            return 0.0, 0.0
        if x.max() < SPAN_FOR_INTERCEPT * x.min():  # too narrow a range to tell a from b
            return 0.0, float(t.sum() / max(x.sum(), 1e-12))
        A = np.column_stack([np.ones_like(x), x])
        (a, b), *_ = np.linalg.lstsq(A, t, rcond=None)
        if a < 0 or b < 0:  # a fit outside physics: back to proportional
            return 0.0, float(t.sum() / max(x.sum(), 1e-12))
        return float(a), float(b)

    def seconds_left(self, now: float = 0.0) -> float:
        """Predicted wall time until every item is done: the running items finish their predicted
        time (never before now), then the pool's order is played out with predicted durations."""
        a, b = self.model()
        free = [
            now + max(a + b * self.sizes[k] - (now - t), 0.0) for k, t in self._started.items() if k not in self._done
        ]
        free += [now] * (self.workers - len(free))
        for k in self.order[self._next :]:
            w = min(range(len(free)), key=free.__getitem__)
            free[w] += a + b * self.sizes[k]
        return max(free) - now
