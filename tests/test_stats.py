"""granjax.fit._stats: the sampling laws behind intervals and goodness of fit, against scipy.stats
(independent implementations: Cephes), and the goodness-of-fit verdicts."""

import math

import numpy as np
import pytest
import scipy.stats

from granjax.fit._stats import GOF_LEVEL, goodness_of_fit, quantile, sigma_level, tail_probabilities

DOFS = [1, 2, 3, 5, 10, 22, 34, 100, 1000, 100_000]


@pytest.mark.parametrize("dof", DOFS)
def test_student_t_quantiles_match_scipy(dof):
    for level in (sigma_level(1.0), 0.9, 0.95, sigma_level(2.0), 0.999):
        assert quantile(level, dof) == pytest.approx(scipy.stats.t.ppf(0.5 + level / 2, dof), rel=1e-12)
        assert quantile(level) == pytest.approx(scipy.stats.norm.ppf(0.5 + level / 2), rel=1e-14)
    assert math.isnan(quantile(0.95, 0))


@pytest.mark.parametrize("dof", DOFS + [2_000_000])
def test_chi_square_tails_match_scipy(dof):
    # the lead factor exp(a ln x - x - lgamma a) loses ~a * eps relative at a = dof / 2
    rtol = max(1e-12, 1e-15 * dof)
    for chi2 in (0.01, 0.3, 1.0, 5.0, 0.25 * dof, dof, 4 * dof, dof + 10 * math.sqrt(2 * dof)):
        upper, lower = tail_probabilities(chi2, dof)
        assert upper == pytest.approx(scipy.stats.chi2.sf(chi2, dof), rel=rtol, abs=1e-300)
        assert lower == pytest.approx(scipy.stats.chi2.cdf(chi2, dof), rel=rtol, abs=1e-300)


def test_goodness_of_fit_verdicts():
    # errors 2x too small: chi2/dof = 4 on 22 dof; 2x too large: 0.25; right: 1
    p, verdict, note = goodness_of_fit(88.0, 22, absolute_sigma=True)
    assert p == pytest.approx(scipy.stats.chi2.sf(88.0, 22)) and p < GOF_LEVEL
    assert verdict.startswith("implausibly large") and "understated" in note and "--scale-errors" in note
    p, verdict, note = goodness_of_fit(5.5, 22, absolute_sigma=True)
    assert scipy.stats.chi2.cdf(5.5, 22) < GOF_LEVEL
    assert verdict.startswith("implausibly small") and "overstated" in note
    p, verdict, note = goodness_of_fit(22.0, 22, absolute_sigma=True)
    assert verdict.startswith("plausible") and note is None
    assert p == pytest.approx(scipy.stats.chi2.sf(22.0, 22))
    # exactly at the level on either side: the note appears just past it
    for q, side in ((1 - GOF_LEVEL, "large"), (GOF_LEVEL, "small")):
        at = scipy.stats.chi2.ppf(q, 22)
        inside = goodness_of_fit(at * (1 - 1e-6) if side == "large" else at * (1 + 1e-6), 22, absolute_sigma=True)
        outside = goodness_of_fit(at * (1 + 1e-6) if side == "large" else at * (1 - 1e-6), 22, absolute_sigma=True)
        assert inside[2] is None and side in outside[1]
    p, verdict, note = goodness_of_fit(88.0, 22, absolute_sigma=False)
    assert p is None and note is None and "by construction" in verdict
    assert np.isnan(tail_probabilities(3.0, 0)[0])
