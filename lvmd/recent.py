"""The last seconds of observations an acquisition node published, for a node that joins late.

A fusion node that starts (or restarts) while the instruments measure queries `obs/*` and gets
these from every acquisition node: its static windows fill and its tracks start at once instead
of after a static period, and the epochs it missed in the last seconds are fused (issue 7 item 3).
"""

from __future__ import annotations

import threading
import time
from collections import deque

#: Seconds kept at least (a static target needs `static_period_s` of them; see `keep_s_for`).
RECENT_MIN_S = 2.0
#: Observations kept at most per node (a 1 kHz tracker fills 2 s with 2000).
RECENT_MAX = 50_000


def keep_s_for(static_period_s: float) -> float:
    return max(RECENT_MIN_S, static_period_s + 0.5)


class RecentObservations:
    """A time-bounded buffer of (key, t_ns, payload), shared by a node's device threads."""

    def __init__(self, keep_s: float = RECENT_MIN_S, max_n: int = RECENT_MAX, now_ns=time.time_ns) -> None:
        self.keep_ns = int(keep_s * 1e9)
        self.now_ns = now_ns
        self._items: deque[tuple[str, int, str | bytes]] = deque(maxlen=max_n)
        self._lock = threading.Lock()

    def add(self, key: str, t_ns: int, payload: str | bytes) -> None:
        with self._lock:
            self._items.append((key, t_ns, payload))
            self._prune(t_ns - self.keep_ns)  # amortised O(1): memory stays at keep_s of data

    def _prune(self, oldest: int) -> None:
        items = self._items
        while items and items[0][1] < oldest:
            items.popleft()

    def __len__(self) -> int:
        return len(self._items)

    def replies(self, part: str = "") -> list[tuple[str, str | bytes]]:
        """What a query gets: the observations of the last `keep_s`, oldest first; `part`: only
        keys containing it ("/obs/" lvm.obs/1 samples, "/obsbatch/" batches, whose time is their
        newest observation's)."""
        oldest = self.now_ns() - self.keep_ns
        with self._lock:
            self._prune(oldest)
            return [(k, p) for k, t, p in self._items if t >= oldest and part in k]
