"""The error rule of a table without an error column, refined from the fit (issue 37): weights
from the model, the floor from the residuals where it dominates; and the shared-lambda
bootstrap's wild draws for a table whose error scale is estimated."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

import granjax
from granjax import couette

N = np.arange(20)
SCENE = {"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}}}


def _truth(lam=4.0, lam_star=1.2):
    return np.exp(np.asarray(couette.profile(N, lam=lam, lam_star=lam_star, fidelity="one_sided").log_v))


def _noisy(rng, v):
    return v + np.hypot(0.05 * v, 1e-4) * rng.normal(size=v.size)


def test_weights_are_the_rule_on_the_model_with_the_floor_of_the_residuals():
    v = _truth()
    res = granjax.fit_scene(SCENE, data={"velocity": pd.DataFrame({"n": N, "v": _noisy(np.random.default_rng(3), v)})},
                            progress=False)
    errors = res.tables["velocity"]["errors"]
    assert errors["refine"] and "refined from the fit" in errors["rule"]
    c = res.curves["velocity"]
    model, data, used = (np.asarray(c[k], float) for k in ("v_model", "v", "v_err_used"))
    floor = errors["floor_value"]
    where = 0.05 * np.abs(model) < floor
    assert where.sum() >= 3
    # the fixed point of the refinement: the floor is the robust scatter of its own points (to
    # the refinement's stopping rule, weights settled to 1e-3 relative: _driver._REFINE_RTOL)
    assert floor == pytest.approx(1.4826 * np.median(np.abs(data - model)[where]), rel=3e-3)
    assert used == pytest.approx(errors["scale"] * np.hypot(0.05 * np.abs(model), floor), rel=3e-3)


def test_given_errors_are_not_refined():
    v = _truth()
    sig = np.hypot(0.05 * v, 1e-4)
    df = pd.DataFrame({"n": N, "v": _noisy(np.random.default_rng(4), v), "v_err": sig})
    res = granjax.fit_scene(SCENE, data={"velocity": df}, progress=False)
    assert not res.tables["velocity"]["errors"].get("refine")
    assert np.asarray(res.curves["velocity"]["v_err_used"], float) == pytest.approx(sig, rel=1e-12)


@pytest.mark.slow
def test_wild_draws_keep_each_points_residual_and_flip_its_sign():
    """A table whose scale is estimated is redrawn as model + r_i / (1 - h_i) e_i (e_i = +-1,
    r_i the fit's residual, h_i its leverage); a table with given errors as model + sigma N(0, 1).
    The leverages are the hat matrix's diagonal: they sum to the free parameters."""
    from granjax.scene import _shared_lambda

    v = _truth()
    rng = np.random.default_rng(5)
    vel = pd.DataFrame({"n": N, "v": _noisy(rng, v)})
    rho = 0.6 * (1 - 0.3 * np.exp(-N / 4.0))
    den = pd.DataFrame({"n": N, "rho": rho + 0.004 * rng.normal(size=N.size), "rho_err": 0.004})
    scene = {"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}, "density": {}},
             "options": {"shared_lambda_bootstrap": 0}}
    res = granjax.fit_scene(scene, data={"velocity": vel, "density": den}, progress=False)
    fit = res.outcome  # the shared model's fit, here also the source of the draws' noise
    lev = {b.table: (np.asarray(fit.quantities.pred[b.table][1])[:b.n] / fit.sigma[b.table]) ** 2
           for b in fit.problem.blocks}
    assert sum(h.sum() for h in lev.values()) == pytest.approx(fit.n_free, rel=1e-6)
    draw = _shared_lambda._resampled(fit.problem, fit, np.random.default_rng(0))
    b_v = next(b for b in fit.problem.blocks if b.table == "velocity")
    d_v = next(b for b in draw.blocks if b.table == "velocity")
    r, r_star = b_v.y - fit.pred("velocity"), d_v.y - fit.pred("velocity")
    assert np.abs(r_star) == pytest.approx(np.abs(r) / (1 - np.minimum(lev["velocity"], 0.99)), rel=1e-9)
    signs = np.sign(r_star / r)
    assert 0 < np.sum(signs > 0) < N.size  # random signs, both present
    b_r = next(b for b in draw.blocks if b.table == "density")
    z = (b_r.y - fit.pred("density")) / 0.004
    z_data = (next(b for b in fit.problem.blocks if b.table == "density").y - fit.pred("density")) / 0.004
    assert not np.allclose(np.abs(z), np.abs(z_data))  # not the data's residuals: Gaussian draws
    assert abs(float(np.mean(z))) < 4 / math.sqrt(N.size) and 0.3 < float(np.std(z)) < 2.0


@pytest.mark.slow
def test_intervals_with_estimated_scales_cover():
    """1,500 profiles without an error column (noise in the rule's shape), their scale
    estimated: the Student-t 95 % intervals of lam_star and depth_e cover 95 % (binomial error
    0.56 %; the bounds are 2.7 errors wide). With the data's own weights and the floor from
    the deepest five points they covered 93.2 % (docs/validation.md §3)."""
    v = _truth()
    rng = np.random.default_rng(37)
    count = 1500
    table = pd.concat([pd.DataFrame({"profile_id": f"p{i:04d}", "n": N, "v": _noisy(rng, v)}) for i in range(count)],
                      ignore_index=True)
    pr = granjax.fit_scene(SCENE, data={"velocity": table}, progress=False).profiles
    ok = np.asarray(pr["converged"], bool)
    assert ok.mean() > 0.99
    q = stats.t.ppf(0.975, np.asarray(pr["dof"], float)[ok])
    b = 1.0 / 1.2 + 0.5 / 4.0
    truth = {"lam_star": 1.2, "depth_e": 4.0 * (-b + math.sqrt(b * b + 2.0 / 4.0))}
    for name, t in truth.items():
        z = (np.asarray(pr[name], float)[ok] - t) / np.asarray(pr[name + "_err"], float)[ok]
        cover = float(np.mean(np.abs(z) < q))
        assert 0.935 < cover < 0.965, (name, cover)
