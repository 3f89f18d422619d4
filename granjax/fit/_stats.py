r"""Sampling laws behind granjax's error bars, intervals and goodness of fit (numpy/scipy, host side).

One convention for every reported likelihood (``least_squares``, ``fit_scene``, ``compare``
and the reports): ``-2 ln L`` of the Gaussian likelihood **without** its normalisation constant
:math:`\sum \ln(2 \pi \sigma_i^2)`, that is ``chi2`` where the error bars are known and
``n ln(chi2 / n)`` where their common scale is estimated from the scatter (profiled out);
``AIC = -2 ln L + 2 k`` and ``BIC = -2 ln L + k ln n``. Differences between fits of the same
data, which is all AIC and BIC are used for, do not depend on the constant.

Intervals: with known error bars the estimate is normal and a ``level`` interval is
``value +- z stderr`` with the normal quantile ``z``; where the error scale is estimated from the
fit's own ``dof`` degrees of freedom the standardised estimate is Student-t with ``dof`` degrees
of freedom, and ``z`` is its quantile (profile-likelihood intervals: the matching
``F(1, dof)`` quantile, ``t^2``).

Goodness of fit: with known error bars ``chi2`` is chi-square with ``dof`` degrees of freedom
where the model and the errors are right; :func:`goodness_of_fit` gives both tail
probabilities and, where one is below :data:`GOF_LEVEL`, what it means.
"""

from __future__ import annotations

import math
from statistics import NormalDist

__all__ = ["quantile", "sigma_level", "tail_probabilities", "goodness_of_fit", "GOF_LEVEL",
           "interval_rule", "aic_convention"]

#: a tail probability of chi2 below this (either side) is an implausible fit
GOF_LEVEL = 1e-3


def quantile(level: float, dof=None) -> float:
    """The two-sided ``level`` quantile of the standardised estimate: normal where ``dof`` is
    None (known error bars), Student-t with ``dof`` degrees of freedom otherwise (NaN where
    ``dof`` < 1)."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if dof is None:
        return NormalDist().inv_cdf(0.5 + level / 2)
    if not dof >= 1:
        return math.nan
    nu = float(dof)
    z = NormalDist().inv_cdf(0.5 + level / 2)
    if nu >= 1000:  # Cornish-Fisher expansion in 1/nu (Abramowitz & Stegun 26.7.5), error O(nu^-5)
        z2 = z * z
        g1 = (z2 + 1) * z / 4
        g2 = ((5 * z2 + 16) * z2 + 3) * z / 96
        g3 = (((3 * z2 + 19) * z2 + 17) * z2 - 15) * z / 384
        g4 = ((((79 * z2 + 776) * z2 + 1482) * z2 - 1920) * z2 - 945) * z / 92160
        return z + (g1 + (g2 + (g3 + g4 / nu) / nu) / nu) / nu

    def coverage(t):  # P(|T| <= t) = 1 - I_{nu/(nu+t^2)}(nu/2, 1/2)
        return 1.0 - _betainc(nu / 2, 0.5, nu / (nu + t * t))

    lo, hi = 0.0, z
    while coverage(hi) < level:
        lo, hi = hi, 2 * hi
    for _ in range(200):  # bisection to the last bit
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        lo, hi = (mid, hi) if coverage(mid) < level else (lo, mid)
    return 0.5 * (lo + hi)


def sigma_level(sigma: float) -> float:
    """The coverage of ``+-sigma`` for a normal estimate (1 -> 0.6827, 2 -> 0.9545)."""
    return math.erf(sigma / math.sqrt(2.0))


def interval_rule(absolute_sigma: bool, dof) -> str:
    """How the result's intervals are formed, in words."""
    if absolute_sigma:
        return "normal quantiles (error bars given)"
    return f"Student-t quantiles with {int(dof)} degrees of freedom (error scale estimated)"


def aic_convention(absolute_sigma: bool | None = None) -> str:
    """granjax's one AIC/BIC convention in words (least_squares' and fit_scene's reports and
    compare print it): ``absolute_sigma`` True (error bars given), False (their scale estimated)
    or None (both kinds of fit, as in a compare table)."""
    like = {True: "chi2 (error bars given)",
            False: "n ln(chi2/n) with the raw chi2 (error scale estimated)",
            None: "chi2 where the error bars are given, n ln(raw chi2/n) per table whose error scale is "
                  "estimated"}[absolute_sigma]
    return (f"AIC = -2 ln L + 2k, BIC = -2 ln L + k ln n, with -2 ln L = {like}, without the "
            "Gaussian normalisation constant")


def tail_probabilities(chi2: float, dof: int) -> tuple[float, float]:
    """``(P(X >= chi2), P(X <= chi2))`` for X chi-square with ``dof`` degrees of freedom."""
    if not (dof >= 1 and math.isfinite(chi2)):
        return math.nan, math.nan
    if chi2 <= 0:
        return 1.0, 0.0
    lower, upper = _gammainc(dof / 2.0, chi2 / 2.0)
    return upper, lower


# The two special functions, in plain Python: scipy.special would do, but importing it costs
# a granjax process a tenth of its start-up budget (benchmarks/DESIGN.md, "Imports"). Tested
# against scipy.special to 1e-12 (tests/test_fit.py). Numerical Recipes (3rd ed.) 6.2, 6.4.

def _gammainc(a: float, x: float) -> tuple[float, float]:
    """``(P(a, x), Q(a, x))``, the regularised incomplete gamma functions: the series for
    x < a + 1 (where P <= ~0.92, so Q = 1 - P keeps its digits), else Lentz's continued
    fraction for Q (the small tail computed directly, not as 1 - P)."""
    lead = math.exp(a * math.log(x) - x - math.lgamma(a))
    if x < a + 1.0:
        term = total = 1.0 / a
        ap = a
        for _ in range(100_000):
            ap += 1.0
            term *= x / ap
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        p = total * lead
        return p, 1.0 - p
    tiny = 1e-300
    b = x + 1.0 - a
    c, d = 1.0 / tiny, 1.0 / b
    h = d
    for i in range(1, 100_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    q = lead * h
    return 1.0 - q, q


def _betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function ``I_x(a, b)`` (Lentz's continued fraction,
    with the symmetry ``I_x(a, b) = 1 - I_{1-x}(b, a)`` where it converges faster)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    lead = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                    + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return lead * _betacf(a, b, x) / a
    return 1.0 - lead * _betacf(b, a, 1.0 - x) / b


def _betacf(a, b, x):
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (tiny if abs(d) < tiny else d)
    h = d
    for m in range(1, 100_000):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (tiny if abs(d) < tiny else d)
        c = 1.0 + aa / c
        c = tiny if abs(c) < tiny else c
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (tiny if abs(d) < tiny else d)
        c = 1.0 + aa / c
        c = tiny if abs(c) < tiny else c
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return h


def goodness_of_fit(chi2: float, dof: int, *, absolute_sigma: bool, scaled_by_option: bool = False):
    """``(p_upper, verdict, note)``: the chi-square tail probability ``P(X >= chi2)``, a one-line
    verdict, and a note (None where the fit is plausible) saying what an implausible chi2/dof
    means and what to do. Where the error scale is estimated chi2/dof is 1 by construction:
    ``p_upper`` is None and the verdict says so."""
    if not absolute_sigma:
        why = ("the error bars were rescaled by the reduced chi-square (scale_errors = true)"
               if scaled_by_option else "the error scale is estimated from the scatter")
        return None, f"not tested: {why}, so chi2/dof = 1 by construction", None
    upper, lower = tail_probabilities(chi2, dof)
    if not math.isfinite(upper):
        return None, "not tested: no degrees of freedom", None
    red = chi2 / dof
    head = f"chi2/dof = {red:.3g} on {int(dof)} degrees of freedom"
    if upper < GOF_LEVEL:
        return upper, f"implausibly large: {head}, P(chi2 >= {chi2:.4g}) = {upper:.2g}", (
            f"goodness of fit: {head} is implausibly large (P(chi2 >= {chi2:.4g}) = {upper:.2g}): "
            "the error bars are understated, or the model does not describe these data; the "
            "parameters' error bars are then too small. Check the residuals, give an error model "
            "([data.<table>.error_model]) or rescale the errors by the reduced chi-square "
            "(--scale-errors, or [options] scale_errors = true)")
    if lower < GOF_LEVEL:
        return upper, f"implausibly small: {head}, P(chi2 <= {chi2:.4g}) = {lower:.2g}", (
            f"goodness of fit: {head} is implausibly small (P(chi2 <= {chi2:.4g}) = {lower:.2g}): "
            "the error bars are overstated (or the points are not independent); the parameters' "
            "error bars are then too large. Check the error column's units, or rescale the "
            "errors by the reduced chi-square (--scale-errors, or [options] scale_errors = true)")
    return upper, f"plausible: {head}, P(chi2 >= {chi2:.4g}) = {upper:.3g}", None
