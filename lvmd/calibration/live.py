"""`lvmd calibrate --live`: the observations of a running site taken from the bus while the
operator moves the body through the plan's stations (issue 12's user story).

Every lvm.obs/1 sample on `obs/*` is kept. Once a second the operator is told where the plan
stands: which station is on ("hold still", seconds left), and, when a station's window has ended,
"captured" with its observations and seed 003 eq. 8's m/dof per sensor; then the network is solved
again on the stations captured so far (when it can be: every sensor to estimate seen; not above
LIVE_RESOLVE_MAX_OBS observations, whose solve would hold up the prompts and starve the
drivers), and its s0 said. After the last station's window (or
Ctrl-C, or --duration) the calibration is solved once more, on everything, and written as offline."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from lvmd.calibration.guidance import Guidance
from lvmd.calibration.mscms1 import MIN_CONNECTIONS, Mscms1
from lvmd.calibration.network import Network
from lvmd.calibration.plan import Plan
from lvmd.calibration.stations import CalibrationError, assign
from lvmd.errors import WireError
from lvmd.model import Observation
from lvmd.site import Site

#: above this many observations of the captured stations the live re-solve is left out: on one
#: host its seconds of CPU starve the drivers (the workshop's 25 000 took the session's time)
LIVE_RESOLVE_MAX_OBS = 10_000
#: after the last window, how long to wait for observations still on their way (s)
GRACE_S = 1.0


class LiveSession:
    def __init__(
        self,
        site: Site,
        plan: Plan,
        say: Callable[[str], None],
        now_ns: Callable[[], int] = time.time_ns,
        publish: Callable[[dict], None] | None = None,
    ):
        self.site, self.plan, self.say, self.now_ns = site, plan, say, now_ns
        self.publish = publish  # lvm.calibprogress/1 once a second (lvmd view shows it)
        self.observations: list[Observation] = []
        self.bad = 0
        self._lock = threading.Lock()
        self._captured: set[str] = set()
        guide = self._guidance(plan)
        self._m_per_dof = dict.fromkeys(guide.kinds, 0.0)
        self._undetermined = guide.missing()
        self._threshold = guide.t
        self._s0: float | None = None

    def _guidance(self, plan: Plan) -> Guidance:
        """seed 003 eq. 8's counters for the sensors `plan` estimates."""
        return Guidance({s: self.site.sensors[s].kind for s in plan.estimated(self.site.sensors)})

    def on_observations(self, obs: list[Observation]) -> None:
        """The feed's callback (lvmd.obsfeed): keep every observation that decoded."""
        with self._lock:
            self.observations.extend(obs)

    def on_bad(self, error: WireError) -> None:
        """The feed's callback for a sample or row that did not decode: counted."""
        with self._lock:
            self.bad += 1

    def _snapshot(self) -> list[Observation]:
        with self._lock:
            return list(self.observations)

    def step(self) -> bool:
        """Tell the operator where the plan stands; True once every station's window is over."""
        now = self.now_ns()
        current = self.plan.station_at(now)
        if current is not None:
            left = (current.t_end_ns - now) / 1e9
            self.say(f"station {current.id}: hold the {current.body} still ({left:.0f} s left)")
        ended = [s for s in self.plan.stations if s.t_end_ns < now and s.id not in self._captured]
        for st in sorted(ended, key=lambda s: s.t_end_ns):
            self._captured.add(st.id)
            self._report_captured(st.id)
        if self.publish is not None:
            self.publish(self.progress(now, current))
        return all(s.t_end_ns + GRACE_S * 1e9 < now for s in self.plan.stations)

    def progress(self, now: int, current=None) -> dict:
        """lvm.calibprogress/1 (docs/wire-format.md): stations done, the one on, per-sensor m/dof
        (seed 003 eq. 8) as of the last captured station, the last live solve's s0, and the sensors
        still below t·dof."""
        return {
            "schema": "lvm.calibprogress/1",
            "site": self.site.name,
            "t_ns": now,
            "method": self.plan.method,
            "stations_total": len(self.plan.stations),
            "stations_done": len(self._captured),
            "current": None
            if current is None
            else {"id": current.id, "body": current.body, "seconds_left": (current.t_end_ns - now) / 1e9},
            "m_per_dof": dict(self._m_per_dof),
            "threshold": self._threshold,
            "undetermined": list(self._undetermined),
            "s0": self._s0,
            "observations": len(self.observations),
        }

    def _report_captured(self, station_id: str) -> None:
        obs = self._snapshot()
        done = [s for s in self.plan.stations if s.id in self._captured]
        sub = replace(self.plan, stations=done, lengths=[x for x in self.plan.lengths if {x.a, x.b} <= self._captured])
        assigned = assign(self.site, sub, obs)
        n_here = sum(1 for _, st in assigned.obs if st == station_id)
        guide = self._guidance(sub)
        for o, _ in assigned.obs:
            guide.add(o.sensor, len(o.components))
        self._m_per_dof = {s: guide.ratio(s) for s in sorted(guide.kinds)}
        self._undetermined = guide.missing()
        self.say(f"captured {station_id}: {n_here} observation(s); {guide.line()}")
        if sub.method != "network" and sub.method not in MIN_CONNECTIONS:
            return  # (cameras: solved once, at the end)
        if len(assigned.obs) > LIVE_RESOLVE_MAX_OBS:
            self.say(f"  not re-solved live ({len(assigned.obs)} observations: the final solve takes them all)")
            return
        self._resolve(sub, obs, guide.determined(), len(done))

    def _resolve(self, sub: Plan, obs: list[Observation], determined: bool, n_done: int) -> None:
        try:
            if sub.method == "network":
                s0, waiting = Network(self.site, sub, obs).solve().s0, ""
            else:  # an MScMS-I procedure: the nodes its necessary conditions still leave out
                res = Mscms1(self.site, sub, obs).solve()
                s0 = res.s0
                waiting = (
                    f", {len(res.rejected)} node(s) not yet localised" if res.rejected else ", every node localised"
                )
        except (CalibrationError, ValueError, RuntimeError, np.linalg.LinAlgError) as e:
            self.say(f"  not solvable yet: {e}")
            return
        self._s0 = float(s0)
        self.say(
            f"  re-solved on {n_done} station(s): s0 = {s0:.3f}{waiting}, "
            f"{'determined' if determined else 'not yet determined by the counts'}"
        )

    def run(self, stop: threading.Event, duration_s: float | None = None) -> list[Observation]:
        """Step once a second until every window is over, `stop` is set or `duration_s` passed."""
        t_end = time.monotonic() + duration_s if duration_s else None
        while not stop.is_set():
            if self.step() or (t_end is not None and time.monotonic() > t_end):
                break
            stop.wait(1.0)
        return self._snapshot()
