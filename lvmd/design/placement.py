"""The genetic-algorithm placement of book §4.5.3.2 (digest book_ch4-5.md §1.6.4 (B), §4(a)).

Individual: n_max sensors × (x, y, z, ω, φ) plus an enable bit, binary-encoded with `bits` per
variable inside the sensor region's bounds (κ is left out: the cone is axially symmetric).
Tournament selection of two, one-point crossover (p_c), bit-flip mutation (p_m), steady-state
replacement of the worst; stop after `generations`. Fitness FF (eq. 4.12) from O1 (sensors saved,
eq. 4.6), O2 (coverage of the probe's two receivers by ≥ n_min devices, eqs. 4.7–4.8) and O3 (PDOP
of the covered points against PDOP_lim, eqs. 4.10–4.11). The book gives no bit resolution and no
enable-bit encoding ([FLAG] in the digest): both are parameters here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from lvmd.design.coverage import fitness, o1, o2_point, o3_point, pdop
from lvmd.geometry import rotation


class SensingModel(Protocol):
    """A sensor's sensing model (lvmd.design.coverage): p(C, R, X) > 0 where X is seen."""

    def p(self, C: np.ndarray, Rot: np.ndarray, X: np.ndarray) -> np.ndarray: ...


@dataclass
class PlacementProblem:
    model: SensingModel
    bounds: np.ndarray  # (5, 2): x, y, z, ω, φ
    receivers_a: np.ndarray  # (m, 3) probe receiver A per measurement point
    receivers_b: np.ndarray  # (m, 3)
    n_max: int = 10
    n_min: int = 4
    pdop_lim: float = 6.0
    K: tuple[float, float, float] = (0.2, 0.5, 0.3)


@dataclass
class GAResult:
    best: np.ndarray  # (n_max, 6): x, y, z, ω, φ, enabled
    best_ff: float
    objectives: tuple[float, float, float]
    history: list[tuple[float, float]] = field(default_factory=list)  # (best, worst) per generation


def decode(problem: PlacementProblem, genome: np.ndarray, bits: int) -> np.ndarray:
    """(n_max, 6) sensors from a bit string of n_max × (5·bits + 1)."""
    g = genome.reshape(problem.n_max, 5 * bits + 1)
    weights = 2.0 ** np.arange(bits - 1, -1, -1)
    vals = (g[:, : 5 * bits].reshape(problem.n_max, 5, bits) @ weights) / (2**bits - 1)
    lo, hi = problem.bounds[:, 0], problem.bounds[:, 1]
    return np.column_stack([lo + vals * (hi - lo), g[:, -1]])


def evaluate(problem: PlacementProblem, sensors: np.ndarray) -> tuple[float, tuple[float, float, float]]:
    """FF and (O1, O2, O3) of a layout."""
    on = sensors[sensors[:, 5] > 0.5]
    O1 = o1(len(on), problem.n_max)
    if len(on) == 0:
        return fitness((O1, 0.0, 0.0), problem.K), (O1, 0.0, 0.0)
    C = on[:, :3]
    Rs = [rotation(w, p, 0.0) for w, p in on[:, 3:5]]
    cov_a = np.array([problem.model.p(C[i], Rs[i], problem.receivers_a) > 0 for i in range(len(on))])
    cov_b = np.array([problem.model.p(C[i], Rs[i], problem.receivers_b) > 0 for i in range(len(on))])
    na, nb = cov_a.sum(0), cov_b.sum(0)
    O2 = float(np.mean([o2_point(a, b, problem.n_min) for a, b in zip(na, nb, strict=True)]))
    o3 = [
        o3_point(
            pdop(C[cov_a[:, j]], problem.receivers_a[j]), pdop(C[cov_b[:, j]], problem.receivers_b[j]), problem.pdop_lim
        )
        for j in range(len(na))
        if na[j] >= problem.n_min and nb[j] >= problem.n_min
    ]
    O3 = float(np.mean(o3)) if o3 else 0.0
    return fitness((O1, O2, O3), problem.K), (O1, O2, O3)


def optimise(
    problem: PlacementProblem,
    rng: np.random.Generator,
    population: int = 30,
    generations: int = 200,
    bits: int = 8,
    p_c: float = 0.9,
    p_m: float | None = None,
) -> GAResult:
    """Steady-state GA of the module docstring; returns the best layout and the per-generation
    (best, worst) fitness."""
    L = problem.n_max * (5 * bits + 1)
    p_m = 1.0 / L if p_m is None else p_m
    pop = rng.integers(0, 2, (population, L))
    ff = np.array([evaluate(problem, decode(problem, g, bits))[0] for g in pop])
    history = []
    for _ in range(generations):

        def pick():
            i, j = rng.integers(0, population, 2)
            return pop[i] if ff[i] >= ff[j] else pop[j]

        a, b = pick().copy(), pick().copy()
        if rng.random() < p_c:
            cut = int(rng.integers(1, L))
            a[cut:], b[cut:] = b[cut:].copy(), a[cut:].copy()
        for child in (a, b):
            flip = rng.random(L) < p_m
            child[flip] ^= 1
            f = evaluate(problem, decode(problem, child, bits))[0]
            worst = int(np.argmin(ff))
            if f > ff[worst]:
                pop[worst], ff[worst] = child, f
        history.append((float(ff.max()), float(ff.min())))
    k = int(np.argmax(ff))
    best = decode(problem, pop[k], bits)
    f, objs = evaluate(problem, best)
    return GAResult(best, f, objs, history)
