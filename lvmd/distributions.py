"""The few quantiles and tails of χ² and the normal law lvmd needs, from `scipy.special`.

`scipy.stats` would give the same numbers but costs about a second of CPU to import, in every
process (daemon, calibrate, each tool); these are the functions `scipy.stats.chi2` and
`scipy.stats.norm` themselves evaluate (scipy's `_continuous_distns`), vectorised like them.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy import special

_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)


def _f(x: ArrayLike) -> np.ndarray:
    return np.asarray(x, dtype=float)


def chi2_ppf(p: ArrayLike, dof: ArrayLike) -> np.ndarray:
    """χ²_p(ν): the lower-tail quantile, 2·P⁻¹(ν/2, p) (regularised incomplete gamma)."""
    return 2.0 * special.gammaincinv(_f(dof) / 2.0, _f(p))


def chi2_isf(q: ArrayLike, dof: ArrayLike) -> np.ndarray:
    """The upper-tail quantile: x with P(χ²_ν > x) = q."""
    return 2.0 * special.gammainccinv(_f(dof) / 2.0, _f(q))


def chi2_sf(x: ArrayLike, dof: ArrayLike) -> np.ndarray:
    """P(χ²_ν > x)."""
    return special.chdtrc(_f(dof), _f(x))


def norm_ppf(p: ArrayLike, loc: ArrayLike = 0.0, scale: ArrayLike = 1.0) -> np.ndarray:
    """The normal law's quantile."""
    return _f(loc) + _f(scale) * special.ndtri(_f(p))


def norm_logpdf(x: ArrayLike) -> np.ndarray:
    return -0.5 * np.square(_f(x)) - _LOG_SQRT_2PI


def norm_logcdf(x: ArrayLike) -> np.ndarray:
    return np.asarray(special.log_ndtr(_f(x)))


def norm_logsf(x: ArrayLike) -> np.ndarray:
    return np.asarray(special.log_ndtr(-_f(x)))
