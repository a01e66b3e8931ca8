"""lvmd.distributions against scipy.stats, the implementation it stands in for (lighter to import)."""

import numpy as np
import pytest
from scipy import stats

from lvmd import distributions as d


@pytest.mark.parametrize("dof", [1, 2, 3, 7, 93, 1000])
@pytest.mark.parametrize("p", [1e-6, 0.025, 0.5, 0.95, 0.999, 1 - 1e-9])
def test_chi2_quantiles_and_tail_are_scipys(p, dof):
    assert d.chi2_ppf(p, dof) == pytest.approx(stats.chi2.ppf(p, dof), rel=1e-10)
    assert d.chi2_isf(p, dof) == pytest.approx(stats.chi2.isf(p, dof), rel=1e-10)
    x = stats.chi2.ppf(p, dof)
    assert d.chi2_sf(x, dof) == pytest.approx(stats.chi2.sf(x, dof), rel=1e-10, abs=1e-300)


def test_normal_functions_are_scipys_far_into_the_tails():
    x = np.linspace(-35.0, 35.0, 141)
    np.testing.assert_allclose(d.norm_logpdf(x), stats.norm.logpdf(x), rtol=1e-13)
    np.testing.assert_allclose(d.norm_logcdf(x), stats.norm.logcdf(x), rtol=1e-12)
    np.testing.assert_allclose(d.norm_logsf(x), stats.norm.logsf(x), rtol=1e-12)
    p = np.array([1e-12, 0.1, 0.5, 0.975])
    np.testing.assert_allclose(d.norm_ppf(p, 2.0, 3.0), stats.norm.ppf(p, 2.0, 3.0), rtol=1e-13)


def test_the_daemon_does_not_load_scipy_stats():
    """The reason the module exists: a process that fuses imports no scipy.stats (≈ 1 s of CPU)."""
    import subprocess
    import sys

    code = "import sys, lvmd.daemon, lvmd.calibration.network; print('scipy.stats' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
