"""Dynamic mode (DESIGN.md §11): a constant-velocity extended Kalman filter per target that takes
every observation at its own time.

State s = (X, Ẋ) in the global frame, m and m/s. Between observations the target moves at
constant velocity disturbed by white-noise acceleration of power spectral density q = a²
(a = `[fusion] dynamic_accel`; q in m²/s³):
    F(Δt) = [[I, Δt·I], [0, I]],   Q(Δt) = q·[[Δt³/3·I, Δt²/2·I], [Δt²/2·I, Δt·I]]
(Bar-Shalom, Li & Kirubarajan, *Estimation with Applications to Tracking and Navigation*, §6.2.2).

Each observation is one block of rows of the cooperative GLS (`lvmd.fusion.gls`, seed 000 eqs.
14–27 with the n1/n2 angular form): its residual r, Jacobian C = ∂h/∂X and covariance R come from
the row functions of `lvmd.fusion.equations` the epoch solver uses, so both modes see one model. The update is
the standard EKF one with gain K = P Cᵀ S⁻¹, S = C P Cᵀ + R, the covariance in Joseph form
(I − KH) P (I − KH)ᵀ + K R Kᵀ, compiled (`lvmd.fusion.kalman`).

- Gating: an observation whose innovation has Mahalanobis d² = rᵀ S⁻¹ r above χ²_{1−α_g}(m) is
  not used, counted, and named in the next point's `gate` check (α_g = `dynamic_gate_alpha`).
- Out of order: observations up to `dynamic_history_s` older than the newest are put in their
  place: the filter goes back to the state before them and runs forward again. Older ones are late.
- Start: a track starts from a fused epoch of the target (the epoch solver localises it from
  simultaneous observations) with zero velocity and σ_v = `V_MAX` per axis; a track that gates
  `MAX_GATED` observations in a row, or hears nothing for `MAX_SILENCE_S`, is dropped and starts
  again the same way. The epoch is an accepted one, or one that failed the energy test (D3) alone:
  a target that moves during the epoch window fails D3 by its motion (at 0.3 m/s a 20 ms window
  spans 6 mm against σ ≈ 0.2 mm), and waiting for an accepted epoch left a moving target untracked
  for seconds or for good. Such a start takes the epoch's covariance scaled by its variance
  factor s0² (the spread the observations show, `start_covariance`); the gate then tests every
  observation that follows. A start from an epoch that failed anything else (observability, the
  operating domain when it decides) is not made.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from lvmd.diagnostics.checks import chi2_quantile, probe_length_verdict
from lvmd.fusion import kalman
from lvmd.model import Check, FusedPoint, Observation
from lvmd.site import Site

V_MAX = 1.0  # m/s: prior σ of each velocity component at track start (book robot: ≤ 1 m/s)
MAX_GATED = 10
MAX_SILENCE_S = 1.0
#: Out-of-order observations re-run exactly when at most this many later ones must be re-run.
MAX_REDO = 8


#: The state fields of a step not yet applied (`Tracker._apply` fills them).
_NO_STATE = np.empty(0)


def gate_threshold(alpha: float, dof: int) -> float:
    return chi2_quantile(1.0 - alpha, dof)


_I6 = np.eye(6)
_E = np.zeros((6, 6))
_E[:3, 3:] = np.eye(3)
_QA, _QB, _QC = np.zeros((6, 6)), np.zeros((6, 6)), np.zeros((6, 6))
_QA[:3, :3] = np.eye(3)
_QB[:3, 3:] = _QB[3:, :3] = np.eye(3)
_QC[3:, 3:] = np.eye(3)


def transition(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """F and Q of the continuous white-noise-acceleration model over dt (module docstring): the
    model's statement, which the compiled prediction (`kalman.predict_into`) is tested against."""
    return _I6 + dt * _E, q * (dt**3 / 3 * _QA + dt**2 / 2 * _QB + dt * _QC)


@dataclass
class _Step:
    """An applied observation, kept to be re-run (its time, sensor, kind code, values and
    covariance, as `Tracker.update_row` takes them) with the state before it."""

    t_ns: int
    sensor: str
    kind: int
    z: np.ndarray
    cov: np.ndarray
    t_before: int
    s_before: np.ndarray
    P_before: np.ndarray


@dataclass
class Track:
    target: str
    t_ns: int
    s: np.ndarray
    P: np.ndarray
    history: list[_Step] = field(default_factory=list)
    gated_in_a_row: int = 0
    gated_since_point: list[str] = field(default_factory=list)
    last_d2: float = 0.0
    last_dof: int = 0
    updates: int = 0


def start_covariance(p: FusedPoint, advisory: set[str]) -> np.ndarray | None:
    """The position covariance a track started from epoch point `p` takes, or None when `p` may
    not start one (module docstring, "Start"): an accepted point's own covariance; for a point
    whose only failed deciding check is the energy test, its covariance × s0² (s0 > 1 there)."""
    if p.cov is None:
        return None
    if p.verdict == "accepted":
        return p.cov
    failed = {c.name for c in p.checks if not c.passed and c.name not in advisory}
    if failed != {"energy"} or p.s0 is None or not np.isfinite(p.s0):
        return None
    return p.cov * max(p.s0, 1.0) ** 2


class Tracker:
    """Every dynamic-mode target's track; `update` returns the points to publish."""

    def __init__(self, site: Site) -> None:
        self.site = site
        f = site.fusion
        self.q = f.dynamic_accel**2
        self.history_ns = int(f.dynamic_history_s * 1e9)
        self.gate_alpha = f.dynamic_gate_alpha
        self.min_period_ns = int(1e9 / f.dynamic_rate_hz) if f.dynamic_rate_hz > 0 else 0
        self.tracks: dict[str, Track] = {}
        self._last_point: dict[str, int] = {}
        self.counters = {
            "updates": 0, "gated": 0, "late": 0, "reordered": 0, "retrodicted": 0, "restarts": 0, "singular": 0,
        }  # fmt: skip
        #: χ² gate of an observation of m rows, by m (index 0 unused)
        self._gates = np.array([0.0, *(gate_threshold(self.gate_alpha, m) for m in (1, 2, 3))])
        #: whether the site has dynamic targets (a track can start only for them)
        self.in_use = f.mode == "dynamic" or "dynamic" in f.targets.values()
        #: the compiled step (lvmd.fusion.kalman), loaded now when a target is dynamic, else at a start
        self._k = kalman.kernels() if self.in_use else None

    def has_track(self, target: str | None) -> bool:
        return target in self.tracks

    def start(self, p: FusedPoint, cov: np.ndarray | None = None) -> None:
        """A new track from a fused epoch (`start_covariance` says which may start one, and with
        what position covariance: `cov`, default the epoch's own)."""
        if self._k is None:
            self._k = kalman.kernels()
        P = np.zeros((6, 6))
        P[:3, :3] = p.cov if cov is None else cov
        P[3:, 3:] = V_MAX**2 * np.eye(3)
        self.tracks[p.target] = Track(p.target, p.t_ns, np.concatenate([p.x, np.zeros(3)]), P)

    def _apply(self, tr: Track, o: _Step, lag_s: float = 0.0) -> bool:
        """Predict to the observation's time and update (`lvmd.fusion.kalman.cv_update`, compiled);
        False when gated. With `lag_s` > 0 the observation is that much older than the state: it is
        applied to the current state through the retrodicted position X − lag·Ẋ, with the process
        noise of the lag added to its R (an approximate out-of-sequence update; Bar-Shalom's
        one-step-lag algorithms are exact only with more bookkeeping). `o` holds the observation
        (its state fields are filled here when it enters the history)."""
        sensor = self.site.sensors[o.sensor]
        s, P, info = np.empty(6), np.empty((6, 6)), np.empty(2)
        if lag_s > 0:
            dt = 0.0
        else:
            dt = (o.t_ns - tr.t_ns) / 1e9 if o.t_ns > tr.t_ns else 0.0
            o.t_before, o.s_before, o.P_before = tr.t_ns, tr.s, tr.P
            tr.history.append(o)
            tr.t_ns = max(tr.t_ns, o.t_ns)
        assert self._k is not None  # a track exists: start() loaded it
        outcome = self._k.cv_update(
            tr.s, tr.P, dt, lag_s, self.q, o.kind, o.z, o.cov, sensor.position, sensor.R, self._gates, s, P, info,
        )  # fmt: skip
        if outcome != kalman.UPDATED:  # gated, or S not positive definite (the track's P is broken)
            tr.s, tr.P = s, P  # the predicted state (retrodicted: the one it had)
            tr.gated_in_a_row += 1  # either way not used; in a row, they restart the track
            tr.gated_since_point.append(o.sensor)
            self.counters["gated" if outcome == kalman.GATED else "singular"] += 1
            return False
        tr.s, tr.P = s, P
        tr.gated_in_a_row = 0
        tr.last_d2, tr.last_dof = float(info[0]), int(info[1])
        tr.updates += 1
        self.counters["updates"] += 1
        return True

    def update(self, obs: Observation) -> list[FusedPoint]:
        """Update the track of `obs.target` (it has one: `has_track`) by `obs` at its own time;
        returns the target's point (and its probe's tip) when the update was used."""
        if obs.target is None:
            raise ValueError("a tracked observation has a target")
        z = np.array([obs.values[c] for c in obs.components])
        return self.update_row(obs.target, obs.t_ns, obs.sensor, kalman.KIND_CODES[obs.kind], z, obs.cov)

    def update_row(
        self, target: str, t_ns: int, sensor: str, kind: int, z: np.ndarray, cov: np.ndarray
    ) -> list[FusedPoint]:
        """`update` from an observation's fields (the columnar path, lvmd.obscolumns): `kind` is a
        `kalman.KIND_CODES` code; `z` and `cov` may be padded to 3 and 3 × 3 (the kernel reads the
        kind's components only)."""
        tr = self.tracks[target]
        if (t_ns - tr.t_ns) > MAX_SILENCE_S * 1e9:
            del self.tracks[target]  # silent too long: the motion model no longer holds
            self.counters["restarts"] += 1
            return []
        step = _Step(t_ns, sensor, kind, z, cov, 0, _NO_STATE, _NO_STATE)
        if t_ns < tr.t_ns:
            if tr.t_ns - t_ns > self.history_ns:
                self.counters["late"] += 1
                return []
            times = [h.t_ns for h in tr.history]
            i = bisect.bisect_right(times, t_ns)
            if i < len(tr.history) and tr.history[i].t_before <= t_ns and len(tr.history) - i <= MAX_REDO:
                # back to the state before the first later observation, then forward in time order
                redo = [step, *tr.history[i:]]
                h0 = tr.history[i]
                tr.t_ns, tr.s, tr.P = h0.t_before, h0.s_before, h0.P_before
                del tr.history[i:]
                self.counters["reordered"] += 1
                ok = [self._apply(tr, o) for o in redo][-1]
            else:
                # many later observations already in (a rotary-laser revolution's time is the
                # middle of its fans, ≈ 8 ms before its second fan decides it, and arrives behind
                # the tracker readings of those ms): update the present state instead of re-running
                # them all; the history cannot take it in, so it starts again
                self.counters["retrodicted"] += 1
                ok = self._apply(tr, step, lag_s=(tr.t_ns - t_ns) / 1e9)
                tr.history.clear()
        else:
            ok = self._apply(tr, step)
        if len(tr.history) > MAX_REDO + 1:  # only the last few can be re-run exactly
            del tr.history[: -MAX_REDO - 1]
        if tr.gated_in_a_row >= MAX_GATED:
            del self.tracks[target]
            self.counters["restarts"] += 1
            return []
        if not ok:
            return []
        if self.min_period_ns and tr.t_ns - self._last_point.get(target, -1 << 62) < self.min_period_ns:
            return []
        self._last_point[target] = tr.t_ns
        out = [self.point(tr, sensor)]
        tip = self._tip(target, tr)
        if tip is not None:
            out.append(tip)
        return out

    def point(self, tr: Track, sensor: str) -> FusedPoint:
        """The track's position at its latest observation, as `lvm.point/1` (method "tracked")."""
        m = tr.last_dof
        gated = tr.gated_since_point
        gate = Check(
            "gate",
            tr.last_d2,
            float(self._gates[m]),
            self.gate_alpha,
            m,
            True,
            sorted(set(gated)) if gated else [],
            f"{len(gated)} observation(s) gated since the last point" if gated else "",
        )
        tr.gated_since_point = []
        vx, vy, vz = tr.s[3:].tolist()
        motion = Check(
            "velocity", math.sqrt(vx * vx + vy * vy + vz * vz), None, None, None, True, [],
            f"v = [{vx:.4f}, {vy:.4f}, {vz:.4f}] m/s",
        )  # fmt: skip
        return FusedPoint(
            site=self.site.name,
            target=tr.target,
            t_ns=tr.t_ns,
            x=tr.s[:3].copy(),
            cov=tr.P[:3, :3].copy(),  # symmetric: the Joseph update writes both halves alike
            method="tracked",
            sensors=[sensor],
            n_obs=1,
            dof=m,
            chi2=tr.last_d2,
            s0=math.sqrt(tr.last_d2 / m) if m else None,
            iterations=0,
            verdict="accepted",
            checks=[gate, motion],
        )

    def _tip(self, target: str, tr: Track) -> FusedPoint | None:
        """A probe's tip from its two tracks at the time of the newer one (book eq. 3.6, §8.7.3):
        the older track is predicted forward to it. (Predicting the newer one back to the older
        time, as this did before, adds a negative process noise Q(Δt < 0): the tip covariance of
        a target updated out of order came out indefinite, down to −1.6e-4 m².)"""
        probe = self.site.probe_of(target)
        if probe is None:
            return None
        other = probe.targets[1] if probe.targets[0] == target else probe.targets[0]
        if other not in self.tracks:
            return None
        tro = self.tracks[other]
        t_ns = max(tr.t_ns, tro.t_ns)
        ta, tb = (tr, tro) if probe.targets[0] == target else (tro, tr)
        V, cov_V, length = np.empty(3), np.empty((3, 3)), np.empty(2)
        # two tracks: independent (book eq. 8.88); the older predicted to the newer's time
        assert self._k is not None
        self._k.tip_of_tracks(
            ta.s, ta.P, (t_ns - ta.t_ns) / 1e9, tb.s, tb.P, (t_ns - tb.t_ns) / 1e9, self.q,
            probe.d_AV, probe.d_AB, probe.sigma_d_AV, probe.sigma_d_AB, V, cov_V, length,
        )  # fmt: skip
        eps, sigma_AB = length.tolist()
        check = probe_length_verdict(eps, probe.sigma_AB or sigma_AB, self.site.diagnostics.alpha, probe.targets)
        return FusedPoint(
            site=self.site.name,
            target=probe.tip,
            t_ns=t_ns,
            x=V,
            cov=cov_V,
            method="tracked",
            sensors=[],
            n_obs=0,
            dof=0,
            chi2=None,
            s0=None,
            iterations=0,
            verdict="accepted" if check.passed else "rejected",
            checks=[check],
        )
