"""The posterior of an incline scene whose cutoff constraints bind (fits/dem_chute_flows),
against quadrature of the same density.

At the fit two constraints are active: the flowing run at 21 deg (h = 19.45) puts h_stop(21 deg)
just below it, the stopped run at 22 deg (h = 9.31) h_stop(22 deg) just above it. The posterior
gives each constraint the width s in ln h of :data:`granjax.scene._posterior.CUTOFF_WIDTH`.

The reference is written here from the scene's data alone (numpy, scipy): the power family
h_stop = xi_0 (tan theta - mu_0)^-nu with xi_0 = 1, the flow rule Fr = beta h / h_stop with the
fit's error bars, flat priors inside the bounds. Its grid is in a = ln h_stop(21 deg) and
b = ln h_stop(22 deg), where the two binding walls are straight lines, with the Jacobian of
(a, b) -> (mu_0, nu); beta, on which the flow rows depend linearly, is integrated in closed form
(a Gaussian truncated at beta >= 0).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.special import log_ndtr, ndtr

SCENE = Path(__file__).resolve().parents[1] / "fits" / "dem_chute_flows" / "scene.toml"


def _quadrature(o, s, n=1500):
    """Posterior means and sds of mu_0, nu, beta of the fit outcome ``o``'s flow table and
    cutoff constraints at width ``s`` (margin 1e-5, as the rows have it)."""
    p = o.problem
    (block,) = p.blocks
    th, h, y = (np.asarray(v, float) for v in (block.x["theta"], block.x["h"], block.y))
    sig = np.asarray(o.sigma["flow"], float)
    c = p.constraints
    cth, ch, cf = np.asarray(c["theta"], float), np.asarray(c["h"], float), np.asarray(c["flowing"], bool)
    assert o.values["xi_0"] == 1.0 and not p.specs["xi_0"].vary
    t1, t2 = np.tan(np.radians(21.0)), np.tan(np.radians(22.0))
    a, b = np.meshgrid(np.linspace(2.2, 3.2, n), np.linspace(1.6, 3.1, n), indexing="ij")
    a, b = a.ravel(), b.ravel()
    # (a, b) -> mu_0: a / b = ln(t1 - mu_0) / ln(t2 - mu_0) rises from its value at mu_0 = 0 to
    # infinity at mu_0 = t1; bisection
    r0 = np.log(t1) / np.log(t2)
    lo, hi = np.zeros_like(a), np.full_like(a, t1)
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        up = np.log(t1 - mid) / np.log(t2 - mid) < a / b
        lo, hi = np.where(up, mid, lo), np.where(up, hi, mid)
    mu = 0.5 * (lo + hi)
    l1, l2 = np.log(t1 - mu), np.log(t2 - mu)
    nu = -a / l1
    det = np.abs(nu * l1 / (t2 - mu) - nu * l2 / (t1 - mu))  # d(a, b) / d(mu_0, nu)
    hs = (np.tan(th)[:, None] - mu) ** -nu
    xk, yk = h[:, None] / hs / sig[:, None], (y / sig)[:, None]
    qa, qb, qc = (xk * xk).sum(0), (xk * yk).sum(0), (yk * yk).sum(0)
    m, sd = qb / qa, 1.0 / np.sqrt(qa)
    log_beta = -0.5 * (qc - qb ** 2 / qa) + 0.5 * np.log(2 * np.pi / qa) + log_ndtr(m / sd)
    z = m / sd
    mills = np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi) / np.maximum(ndtr(z), 1e-300)
    e_beta, e_beta2 = m + sd * mills, m * m + sd * sd + m * sd * mills
    chs = (np.tan(cth)[:, None] - mu) ** -nu
    g = np.where(cf[:, None], np.log(chs / ch[:, None]), np.log(ch[:, None] / chs))
    wall = (np.maximum(g + 1e-5, 0.0) / s) ** 2
    logd = log_beta - 0.5 * wall.sum(0) - np.log(det)
    ok = np.isfinite(logd) & (a > b) & (a / b > r0) & (nu >= p.specs["nu"].min) & (nu <= p.specs["nu"].max)
    w = np.where(ok, np.exp(np.where(ok, logd, -np.inf) - np.max(logd[ok])), 0.0)
    w = w.reshape(n, n)
    edge = (w[0].sum() + w[-1].sum() + w[:, 0].sum() + w[:, -1].sum()) / w.sum()
    assert edge < 1e-9, "the quadrature grid cuts off posterior mass"
    w = w.ravel() / w.sum()
    out = {}
    for name, f, f2 in (("mu_0", mu, mu * mu), ("nu", nu, nu * nu), ("beta", e_beta, e_beta2)):
        mean = float(np.sum(w * f))
        out[name] = (mean, float(np.sqrt(np.sum(w * f2) - mean * mean)))
    return out


@pytest.fixture(scope="module")
def fitted():
    from granjax.scene import fit_scene

    res = fit_scene(SCENE)
    assert [a["theta_deg"] for a in res.cutoff["active"]] == [21.0, 22.0]
    return res


@pytest.mark.slow
def test_quadrature_barely_moves_below_the_default_width(fitted):
    """The default width is in the hard-wall limit: s = 0.001 and s = 0.01 give posterior means
    within 0.15 sd of each other (while the fit's own error bars, conditional on the binding
    constraints, are 100 times smaller than the posterior's sd)."""
    from granjax.scene._posterior import CUTOFF_WIDTH

    hard, soft = _quadrature(fitted.outcome, CUTOFF_WIDTH / 10), _quadrature(fitted.outcome, CUTOFF_WIDTH)
    for name in hard:
        assert abs(hard[name][0] - soft[name][0]) < 0.15 * soft[name][1], name
        assert abs(hard[name][1] / soft[name][1] - 1) < 0.05, name
    assert soft["mu_0"][1] > 100 * fitted.outcome.stderr["mu_0"]


@pytest.mark.slow
def test_posterior_on_binding_cutoff_matches_quadrature(fitted):
    """``--posterior`` on fits/dem_chute_flows (the CLI's defaults): no divergent transition,
    r_hat < 1.02 (and a note for any r_hat >= 1.01), and mean and sd of every parameter within
    3 Monte-Carlo standard errors
    (arviz) of the quadrature."""
    import arviz as az

    from granjax.scene import _posterior

    post = _posterior.attach_posterior(fitted)
    out = fitted.extra["posterior"]
    assert out["cutoff_width"] == _posterior.CUTOFF_WIDTH
    assert "walls 0.01 wide in ln h" in out["sampler"]
    assert out["divergences"] == [0, 0, 0, 0]
    # R-hat below 1.02, not 1.01: near the binding walls the chains mix slowly (a bulk ESS of
    # 500-800 in 4,000 draws for mu_0), and the largest R-hat after ``auto`` lies between 1.002 and
    # 1.011 (measured on an AMD EPYC, seeds 0-5: 1.0102 (seed 0), 1.0032, 1.0086, 1.0071, 1.0026,
    # 1.0087; on the CPU of earlier runs seed 0 gave 1.007: XLA's code for the host CPU rounds
    # differently, and the chains follow the last bits). What the result owes the user is to say
    # so (below); what this test holds is that the chains agree to 2 % and that their means and
    # sds match the quadrature within 3 Monte-Carlo standard errors
    r_hat = {name: r["r_hat"] for name, r in out["summary"].items()}
    assert max(r_hat.values()) < 1.02, r_hat
    for name, r in r_hat.items():
        flagged = [n for n in fitted.notes if n.startswith(f"posterior: r_hat {r:.3f} for {name}:")]
        assert len(flagged) == (r >= _posterior.R_HAT_MAX), (name, r, fitted.notes)
    assert not any("steep wall" in n for n in fitted.notes)
    ref = _quadrature(fitted.outcome, _posterior.CUTOFF_WIDTH)
    idata = post.to_arviz()
    se_mean, se_sd = az.mcse(idata, method="mean"), az.mcse(idata, method="sd")
    for name, (mean, sd) in ref.items():
        d = np.asarray(post.draws[name], float)
        assert abs(d.mean() - mean) < 3 * float(se_mean[name]), (name, d.mean(), mean)
        assert abs(d.std() - sd) < 3 * float(se_sd[name]), (name, d.std(), sd)


@pytest.mark.slow
def test_report_prints_the_scale_bracket_resolved(fitted):
    """The bracket the runs allow for xi_0 is 1e-5 wide here: the report prints both ends with
    digits enough to tell them apart and from 1 (it printed "[1, 1)")."""
    import re

    b = fitted.cutoff["scale_bracket"]
    assert b["min"] < 1.0 < b["max"] and b["max"] - b["min"] < 1e-4
    (line,) = [ln for ln in fitted.report().splitlines() if "the runs allow xi_0" in ln]
    lo, hi = (float(v) for v in re.search(r"\[([^,]+), ([^)]+)\)", line).groups())
    assert lo < 1.0 < hi
    assert abs(lo - b["min"]) < 0.05 * (b["max"] - b["min"]) and abs(hi - b["max"]) < 0.05 * (b["max"] - b["min"])
