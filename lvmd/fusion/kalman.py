"""The tracker's inner step compiled (issue 13): predict, the observation's rows, gate and update
of the constant-velocity EKF of `lvmd.fusion.tracking`, for one observation, in one call.

Why compiled: a tracker update is ~15 numpy calls on 6×6 and 3×3 arrays, and at that size each
call costs 1–2 µs whatever its work: ≈ 130 µs of Python and numpy per observation, the largest
cost of the fusion node at full workshop rates (docs/performance.md). The same arithmetic as
scalar loops compiled by numba is a few µs. Without numba (a platform with no wheel) the same
functions run as plain Python: slower, the same numbers.

The rows are the observation model of `lvmd.fusion.equations` written out for one observation
(`observation_rows`: distance seed 000 eqs. 14–18 unsquared, angular eqs. 19–24 in the n1/n2 form
with the MLPU covariance of eqs. 30–32, hybrid eqs. 25–27 with J35 of eq. 35); tests hold the two
equal (tests/unit/fusion/test_kalman.py). The filter is the one of `lvmd.fusion.tracking`'s
docstring; the covariance update is in Joseph form, (I − KH) P (I − KH)ᵀ + K R Kᵀ, which stays
positive semi-definite under round-off where P − K S Kᵀ need not.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import stat
import tempfile
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import numpy as np

log = logging.getLogger("lvmd.fusion")

KIND_CODES = {"distance": 0, "angles": 1, "hybrid": 2}
#: cv_update's outcomes
UPDATED, GATED, SINGULAR = 0, 1, 2


def _private_cache_dir() -> None:
    """Give numba a cache directory it can write when it would find none: its own (next to this
    file, then ~/.cache) may be read-only to a service user with no home. The fallback is a
    directory in the temporary directory owned by this user with mode 0700 (numba's cache holds
    pickles: one another user could write would run their code here). The systemd unit sets
    NUMBA_CACHE_DIR itself (CacheDirectory=lvmd)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    here = os.path.join(os.path.dirname(__file__), "__pycache__")
    home_cache = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "numba")
    for d in (here, home_cache):
        probe = d if os.path.isdir(d) else os.path.dirname(d)
        if os.path.isdir(probe) and os.access(probe, os.W_OK | os.X_OK):
            return
    d = os.path.join(tempfile.gettempdir(), f"lvmd-numba-{os.getuid()}")
    try:
        os.makedirs(d, mode=0o700, exist_ok=True)
        st = os.stat(d, follow_symlinks=False)
        if stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & 0o077:
            os.environ["NUMBA_CACHE_DIR"] = d
    except OSError:  # no cache: compiled at each start
        pass


def compiler() -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """numba's njit with an on-disk cache when it can have one (with none, it compiles at each
    start: ≈ 5 s on a 2-core host), or no compiler at all."""
    _private_cache_dir()
    try:
        from numba import njit
    except ImportError:  # pragma: no cover - numba is a dependency; this keeps a wheel-less platform working
        log.warning("numba is not installed: the tracker runs its step in plain Python (slower)")
        return lambda f: f

    def compile_(f: Callable[..., Any]) -> Callable[..., Any]:
        try:
            return njit(cache=True)(f)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            return njit(f)

    return compile_


def _mul(A, B, n, k, m, out):
    """out[:n, :m] = A[:n, :k] B[:k, :m], as loops (these are at most 6 × 6)."""
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for q in range(k):
                acc += A[i, q] * B[q, j]
            out[i, j] = acc


def observation_rows_1(kind, z, zcov, X0, Rs, X, r, C, S):
    """Rows of one observation at X (`lvmd.fusion.equations.observation_rows`, one observation):
    fills the residual r (m), the Jacobian C = ∂ĥ/∂X (m × 3) and the row covariance S (m × m);
    returns m. `Rs` is the sensor's local-to-global rotation, X0 its position."""
    dx = X[0] - X0[0]
    dy = X[1] - X0[1]
    dz = X[2] - X0[2]
    if kind == 0:  # distance: r = d̂ − ‖X − X0‖, C = unit vector, S = σ_d²
        g = math.sqrt(dx * dx + dy * dy + dz * dz)
        r[0] = z[0] - g
        gg = g if g > 0.0 else 1.0
        C[0, 0] = dx / gg
        C[0, 1] = dy / gg
        C[0, 2] = dz / gg
        S[0, 0] = zcov[0, 0]
        return 1
    if kind == 1:  # angles: C = n Rᵀ, r = C X0 − C X, S = J Σ Jᵀ (MLPU)
        st = math.sin(z[0])
        ct = math.cos(z[0])
        sp = math.sin(z[1])
        cp = math.cos(z[1])
        n1x, n1y, n1z = st, -ct, 0.0
        n2x, n2y, n2z = ct * sp, st * sp, -cp
        for j in range(3):
            C[0, j] = n1x * Rs[j, 0] + n1y * Rs[j, 1] + n1z * Rs[j, 2]
            C[1, j] = n2x * Rs[j, 0] + n2y * Rs[j, 1] + n2z * Rs[j, 2]
        for i in range(2):
            r[i] = (C[i, 0] * X0[0] + C[i, 1] * X0[1] + C[i, 2] * X0[2]) - (
                C[i, 0] * X[0] + C[i, 1] * X[1] + C[i, 2] * X[2]
            )
        lx = Rs[0, 0] * dx + Rs[1, 0] * dy + Rs[2, 0] * dz
        ly = Rs[0, 1] * dx + Rs[1, 1] * dy + Rs[2, 1] * dz
        lz = Rs[0, 2] * dx + Rs[1, 2] * dy + Rs[2, 2] * dz
        j00 = ct * lx + st * ly
        j10 = -st * sp * lx + ct * sp * ly
        j11 = ct * cp * lx + st * cp * ly + sp * lz
        a, b, c, d = zcov[0, 0], zcov[0, 1], zcov[1, 0], zcov[1, 1]
        S[0, 0] = j00 * a * j00 + 1e-24
        S[0, 1] = j00 * (a * j10 + b * j11)
        S[1, 0] = (j10 * a + j11 * c) * j00
        S[1, 1] = (j10 * a + j11 * c) * j10 + (j10 * b + j11 * d) * j11 + 1e-24
        return 2
    # hybrid: C = Rᵀ, r = Rᵀ X0 + t(d, θ, φ) − Rᵀ X, S = J35 Σ J35ᵀ
    d = z[0]
    ct = math.cos(z[1])
    st = math.sin(z[1])
    cp = math.cos(z[2])
    sp = math.sin(z[2])
    t0, t1, t2 = cp * ct * d, cp * st * d, sp * d
    for i in range(3):
        for j in range(3):
            C[i, j] = Rs[j, i]
    t = (t0, t1, t2)
    for i in range(3):
        r[i] = (
            (C[i, 0] * X0[0] + C[i, 1] * X0[1] + C[i, 2] * X0[2])
            + t[i]
            - (C[i, 0] * X[0] + C[i, 1] * X[1] + C[i, 2] * X[2])
        )
    J = np.empty((3, 3))
    J[0, 0], J[0, 1], J[0, 2] = cp * ct, -d * cp * st, -d * sp * ct
    J[1, 0], J[1, 1], J[1, 2] = cp * st, d * cp * ct, -d * sp * st
    J[2, 0], J[2, 1], J[2, 2] = sp, 0.0, d * cp
    JS = np.empty((3, 3))
    _mul(J, zcov, 3, 3, 3, JS)
    _mul(JS, J.T, 3, 3, 3, S)
    return 3


def _inverse_spd(S, m, out):
    """S⁻¹ (m ≤ 3) by its Cholesky factor, S⁻¹ = L⁻ᵀ L⁻¹; False when S is not positive definite."""
    L = np.zeros((3, 3))
    for j in range(m):
        acc = S[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not acc > 0.0:
            return False
        L[j, j] = math.sqrt(acc)
        for i in range(j + 1, m):
            acc = S[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / L[j, j]
    M = np.zeros((3, 3))  # M = L⁻¹, lower triangular
    for i in range(m):
        M[i, i] = 1.0 / L[i, i]
        for j in range(i):
            acc = 0.0
            for k in range(j, i):
                acc -= L[i, k] * M[k, j]
            M[i, j] = acc / L[i, i]
    for i in range(m):
        for j in range(m):
            acc = 0.0
            for k in range(max(i, j), m):
                acc += M[k, i] * M[k, j]
            out[i, j] = acc
    return True


def predict_into(s, P, dt, q, s_out, P_out):
    """F s and F P Fᵀ + Q of the constant-velocity model over dt (`tracking.transition`)."""
    q3, q2, q1 = q * dt * dt * dt / 3.0, q * dt * dt / 2.0, q * dt
    for i in range(3):
        s_out[i] = s[i] + dt * s[i + 3]
        s_out[i + 3] = s[i + 3]
    for i in range(3):
        for j in range(3):
            pp, pv, vp, vv = P[i, j], P[i, j + 3], P[i + 3, j], P[i + 3, j + 3]
            P_out[i, j] = pp + dt * (pv + vp) + dt * dt * vv
            P_out[i, j + 3] = pv + dt * vv
            P_out[i + 3, j] = vp + dt * vv
            P_out[i + 3, j + 3] = vv
        P_out[i, i] += q3
        P_out[i, i + 3] += q2
        P_out[i + 3, i] += q2
        P_out[i + 3, i + 3] += q1


def _correct(s, P, PHt, Sinv, H, R, r, m):
    """The update with gain K = P Hᵀ S⁻¹, in place: s ← s + K r, P ← A P Aᵀ + K R Kᵀ, A = I − K H
    (Joseph form)."""
    K = np.zeros((6, 3))
    _mul(PHt, Sinv, 6, m, m, K)
    for i in range(6):
        acc = 0.0
        for j in range(m):
            acc += K[i, j] * r[j]
        s[i] += acc
    A = np.zeros((6, 6))
    for i in range(6):
        for j in range(6):
            acc = 1.0 if i == j else 0.0
            for k in range(m):
                acc -= K[i, k] * H[k, j]
            A[i, j] = acc
    AP, KR = np.zeros((6, 6)), np.zeros((6, 3))
    _mul(A, P, 6, 6, 6, AP)
    _mul(K, R, 6, m, m, KR)
    for i in range(6):
        for j in range(i, 6):
            acc = 0.0
            for k in range(6):
                acc += AP[i, k] * A[j, k]
            for k in range(m):
                acc += KR[i, k] * K[j, k]
            P[i, j] = acc
            P[j, i] = acc


def cv_update(s, P, dt, lag, q, kind, z, zcov, X0, Rs, gates, s_out, P_out, info):
    """One observation into the track (`tracking.Tracker._apply`): predicted by dt > 0 first, or,
    with lag > 0, applied to the present state through X − lag·Ẋ with q·lag³/3·C Cᵀ added to its
    covariance. Writes the new state to s_out, P_out (the predicted one when gated) and
    info = (d², m); returns UPDATED, GATED (d² > gates[m]) or SINGULAR (S not positive definite:
    the state is left as it was)."""
    r = np.empty(3)
    C = np.zeros((3, 3))
    R = np.zeros((3, 3))
    H = np.zeros((3, 6))
    if lag <= 0.0 and dt > 0.0:
        predict_into(s, P, dt, q, s_out, P_out)
    else:
        s_out[:] = s
        P_out[:, :] = P
    X = np.empty(3)  # where the rows are taken: the position, or with a lag the retrodicted one
    for i in range(3):
        X[i] = s_out[i] - lag * s_out[i + 3]
    m = observation_rows_1(kind, z, zcov, X0, Rs, X, r, C, R)
    k3 = q * lag * lag * lag / 3.0
    for i in range(m):
        for j in range(3):
            H[i, j] = C[i, j]  # ∂h/∂X, and through X − lag·Ẋ, ∂h/∂Ẋ = −lag·C
            H[i, j + 3] = -lag * C[i, j]
        if lag > 0.0:
            for j in range(m):
                R[i, j] += k3 * (C[i, 0] * C[j, 0] + C[i, 1] * C[j, 1] + C[i, 2] * C[j, 2])
    PHt, S = np.zeros((6, 3)), np.zeros((3, 3))
    _mul(P_out, H.T, 6, 6, m, PHt)
    _mul(H, PHt, m, 6, m, S)  # S = H P Hᵀ + R
    for i in range(m):
        for j in range(m):
            S[i, j] += R[i, j]
    Sinv = np.zeros((3, 3))
    info[1] = m
    if not _inverse_spd(S, m, Sinv):
        info[0] = np.nan
        return SINGULAR
    d2 = 0.0
    for i in range(m):
        for j in range(m):
            d2 += r[i] * Sinv[i, j] * r[j]
    info[0] = d2
    if d2 > gates[m]:
        return GATED
    _correct(s_out, P_out, PHt, Sinv, H, R, r, m)
    return UPDATED


def tip_of_tracks(sA, PA, dtA, sB, PB, dtB, q, d_AV, d_AB, s_dAV, s_dAB, V, cov_V, length):
    """A probe's tip from its two independent tracks (`tracking.Tracker._tip`), each predicted by
    its dt ≥ 0 to a common time: V = A + (B − A) t, t = d_AV/d_AB (book eq. 3.6), and Σ_V = J Σ_E Jᵀ
    of book eq. 8.86 with block-diagonal Σ_E (eq. 8.88) in closed form,
        (1 − t)² Σ_A + t² Σ_B + w wᵀ (σ²_d(A−V)/d²_AB + σ²_d(A−B) d²_AV/d⁴_AB),  w = B − A
    (`lvmd.fusion.probe.probe_tip`, tested equal). Writes V, Σ_V and length = (ε_AB, σ_AB):
    ε_AB = ‖B − A‖ − d_AB and its σ by propagation, √(uᵀ(Σ_A + Σ_B)u + σ²_d(A−B)) with
    u = w/‖w‖ (book §6.4; `lvmd.diagnostics.checks.propagated_sigma_AB`)."""
    t = d_AV / d_AB
    k = s_dAV * s_dAV / (d_AB * d_AB) + s_dAB * s_dAB * d_AV * d_AV / (d_AB * d_AB * d_AB * d_AB)
    qA = q * dtA * dtA * dtA / 3.0
    qB = q * dtB * dtB * dtB / 3.0
    w = np.empty(3)
    for i in range(3):
        a = sA[i] + dtA * sA[i + 3]
        b = sB[i] + dtB * sB[i + 3]
        w[i] = b - a
        V[i] = a + w[i] * t
    nw = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    u = w / (nw if nw > 0.0 else 1.0)
    var = s_dAB * s_dAB
    for i in range(3):
        for j in range(3):
            cA = PA[i, j] + dtA * (PA[i, j + 3] + PA[i + 3, j]) + dtA * dtA * PA[i + 3, j + 3]
            cB = PB[i, j] + dtB * (PB[i, j + 3] + PB[i + 3, j]) + dtB * dtB * PB[i + 3, j + 3]
            if i == j:
                cA += qA
                cB += qB
            cov_V[i, j] = (1.0 - t) * (1.0 - t) * cA + t * t * cB + k * w[i] * w[j]
            var += u[i] * (cA + cB) * u[j]
    length[0] = nw - d_AB
    length[1] = math.sqrt(var) if var > 0.0 else 0.0


#: The kernels, callees first (so that a kernel's calls resolve to the compiled ones).
KERNELS = ("_mul", "observation_rows_1", "_inverse_spd", "predict_into", "_correct", "cv_update", "tip_of_tracks")


@functools.cache
def kernels() -> SimpleNamespace:
    """The compiled kernels, by name. numba is imported, and each kernel compiled (or loaded from
    its cache) and run once, on the first call, so that neither an acquisition node nor a site
    without dynamic targets loads numba (≈ 50 MiB), and the first tracked observation of a live
    loop does not wait for the compiler."""
    jit = compiler()
    g = globals()
    for name in KERNELS:
        g[name] = jit(g[name])
    k = SimpleNamespace(**{name: g[name] for name in KERNELS})
    s, P = np.zeros(6), np.eye(6)
    s_out, P_out, info = np.empty(6), np.empty((6, 6)), np.empty(2)
    gates = np.array([0.0, 10.0, 10.0, 10.0])
    X0, Rs = np.array([0.0, 0.0, 0.0]), np.eye(3)
    s[:3] = 1.0
    for kind, z in ((0, np.array([1.7])), (1, np.array([0.7, 0.6])), (2, np.array([1.7, 0.7, 0.6]))):
        zcov = np.eye(len(z)) * 1e-6
        k.cv_update(s, P, 0.01, 0.0, 1.0, kind, z, zcov, X0, Rs, gates, s_out, P_out, info)
        k.cv_update(s, P, 0.0, 0.01, 1.0, kind, z, zcov, X0, Rs, gates, s_out, P_out, info)
    k.tip_of_tracks(s, P, 0.01, s_out, P, 0.0, 1.0, 0.5, 0.4, 1e-5, 1e-5, np.empty(3), np.empty((3, 3)), np.empty(2))
    return k
