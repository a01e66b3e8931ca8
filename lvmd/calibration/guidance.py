"""Guidance while stations are taken (seed 003 §3, eq. 8): a counter m per sensor of the scalar
measurements it has made of the bodies' targets, against t · dof (dof 3 for a distance sensor, 6
for angular and hybrid ones; t a threshold, 2 in the paper's example). A sensor is satisfied when
m ≥ t·dof; the network has enough when every sensor to estimate is.

The count is necessary, not sufficient (digest §4.3 [R]): repeated views of one pose add counts
without geometry. The adjustment's covariance says the rest (the report's U per sensor)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from lvmd.calibration.stations import dof_of

#: seed 003 §3: "In a later example, t will be set to 2."
DEFAULT_T = 2.0


@dataclass
class Guidance:
    kinds: dict[str, str]  # sensor id → kind, for the sensors to estimate
    t: float = DEFAULT_T
    m: Counter = field(default_factory=Counter)

    def add(self, sensor: str, n_components: int) -> None:
        """One observation of a target: +1 for a distance, +2 for angles, +3 for a hybrid."""
        if sensor in self.kinds:
            self.m[sensor] += n_components

    def ratio(self, sensor: str) -> float:
        """m/dof (seed 003 Table 1's progress indicator)."""
        return self.m[sensor] / dof_of(self.kinds[sensor])

    def missing(self) -> list[str]:
        """Sensors not yet at m ≥ t·dof, in id order."""
        return sorted(s for s in self.kinds if self.ratio(s) < self.t)

    def determined(self) -> bool:
        return not self.missing()

    def line(self) -> str:
        """One line for the operator: each sensor's m/dof, and what is still missing."""
        parts = " ".join(f"{s}={self.ratio(s):.2f}" for s in sorted(self.kinds))
        miss = self.missing()
        return f"m/dof: {parts}; " + (
            f"still below {self.t:g}: {', '.join(miss)}" if miss else "every sensor has enough"
        )
