"""The notes ``--posterior`` adds when r_hat says the chains disagree: a chain in another mode is
named (more draws do not cure it); slow mixing says to draw more; mixed chains get no note."""

import re
import types

import numpy as np
import pytest

from granjax.scene._posterior import mixing_notes


def _summary(draws):
    import arviz as az

    rhat = az.rhat(az.convert_to_dataset({k: v for k, v in draws.items()}))
    return {k: {"r_hat": float(rhat[k])} for k in draws}


def test_a_chain_in_another_mode_is_named():
    rng = np.random.default_rng(1)
    d = rng.normal(0.7, 0.1, size=(4, 1000))
    d[2, 300:440] = rng.normal(30.0, 5.0, size=140)  # chain 2 visits a far mode, 14 % of its draws
    ok = rng.normal(5.0, 1.0, size=(4, 1000))
    notes = mixing_notes(_summary({"lam_star": d, "log_v0": ok}), {"lam_star": d, "log_v0": ok})
    assert len(notes) == 1
    assert "lam_star" in notes[0] and re.search(r"chain 2 \(1[45] % of its draws\)", notes[0]) and "another mode" in notes[0]


def test_slow_mixing_says_draw_more():
    rng = np.random.default_rng(2)
    # four chains of a random walk: r_hat well above 1.01, no chain far outside the others' spread
    d = np.cumsum(rng.normal(0.0, 1.0, size=(4, 400)), axis=1) * 0.05 + rng.normal(0.0, 1.0, size=(4, 400))
    s = _summary({"lam": d})
    assert s["lam"]["r_hat"] >= 1.01
    notes = mixing_notes(s, {"lam": d})
    assert len(notes) == 1 and "have not mixed; draw more" in notes[0] and "outside the range" not in notes[0]


def test_mixed_chains_get_no_note():
    d = np.random.default_rng(3).normal(size=(4, 1000))
    s = _summary({"a": d})
    assert s["a"]["r_hat"] < 1.01
    assert mixing_notes(s, {"a": d}) == []


def _fake_posterior(fit, draws, betas):
    from granjax.fit import Posterior

    shape = next(iter(draws.values())).shape
    return Posterior(draws=draws, divergent=np.zeros(shape, bool), step_size=np.ones(shape[0]),
                     n_leapfrog=np.ones(shape, int), fit=fit, fixed={}, betas=betas,
                     swap_acceptance=np.full((shape[0], len(betas) - 1), 0.5))


def test_auto_temperatures_resample_with_replica_exchange_only_when_nuts_disagrees(monkeypatch):
    """``--posterior-temperatures auto``: NUTS alone first; replica exchange from the same seed
    when its chains disagree, and the result says so; NUTS alone kept when they agree."""
    from pathlib import Path

    import granjax.fit
    from granjax.scene import _posterior, fit_scene

    scene = Path(__file__).resolve().parents[1] / "fits" / "guillard2016_shear" / "scene.toml"
    rng = np.random.default_rng(3)
    apart = rng.normal(0.0, 1.0, size=(4, 200))
    apart[1] += 3.0  # one chain elsewhere
    mixed = rng.normal(0.0, 1.0, size=(4, 200))
    for first, expect in ((apart, [1, _posterior.AUTO_TEMPERATURES]), (mixed, [1])):
        calls = []

        def fake(residuals, params, *, temperatures=1, key=None, first=first, calls=calls, **kw):
            calls.append((temperatures, key))
            names = [n for n, p in params.items() if p.vary]
            k = 1 if temperatures == 1 else temperatures
            d = first if k == 1 else mixed
            return _fake_posterior(None, {n: d for n in names}, (1.0,) if k == 1
                                   else tuple(0.5 ** i for i in range(k)))

        monkeypatch.setattr(granjax.fit, "sample", fake)
        res = fit_scene(scene, fidelity="one_sided")
        _posterior.attach_posterior(res, num_warmup=10, num_samples=200, seed=7)
        assert [c[0] for c in calls] == expect and all(c[1] == 7 for c in calls)
        post = res.extra["posterior"]
        if len(expect) == 2:
            assert post["why"].startswith("NUTS alone: r_hat") and "replica exchange, 8" in post["why"]
            assert any(n.startswith("posterior: NUTS alone: r_hat") for n in res.notes)
            assert len(post["temperatures"]) == 8 and "replica exchange" in post["sampler"]
            assert np.asarray(post["swap_acceptance"]).shape == (4, 7)
        else:
            assert post["why"] is None and post["temperatures"] == [1.0]
            assert "replica exchange" not in post["sampler"]
        assert max(s["r_hat"] for s in post["summary"].values()) < 1.01


@pytest.mark.slow
def test_divergences_at_an_active_cutoff_wall_are_explained(monkeypatch):
    """Divergent transitions on a scene whose cutoff constraints bind get the note that names
    the wall (its width) and the constraints in result.json; the sampler is handed the rows
    of that width (1/s where the fit has 1e4)."""
    from pathlib import Path

    import granjax.fit
    from granjax.scene import _driver, _posterior, fit_scene
    from granjax.scene.kinds.incline import _model as _incline

    scene = Path(__file__).resolve().parents[1] / "fits" / "dem_chute_flows" / "scene.toml"
    res = fit_scene(scene)
    assert res.cutoff["active"]
    mixed = np.random.default_rng(4).normal(size=(4, 200))

    seen = {}

    def fake(residuals, params, *, temperatures=1, **kw):
        seen["model"] = residuals.model
        post = _fake_posterior(None, {n: mixed for n, p in params.items() if p.vary}, (1.0,))
        post.divergent[0, :3] = True
        return post

    monkeypatch.setattr(granjax.fit, "sample", fake)
    _posterior.attach_posterior(res, num_warmup=10, num_samples=200, temperatures=1, cutoff_width=0.004)
    assert "posterior: 3 divergent transition(s)" in res.notes
    wall = [n for n in res.notes if "steep wall" in n]
    assert len(wall) == 1 and "0.004 wide in ln h" in wall[0]
    assert "cutoff.active" in wall[0] and "--posterior-cutoff-width" in wall[0]
    assert res.extra["posterior"]["cutoff_width"] == 0.004
    # the rows the sampler sees: (g + margin)/s where the fit's are 1e4 (g + margin)
    assert res.outcome.problem.model.penalty_weight == _incline.PENALTY_WEIGHT == 1e4
    assert seen["model"].penalty_weight == pytest.approx(250.0)
    p = res.outcome.problem
    data = _driver._data(p, _driver._sizes([p]), res.outcome.sigma)
    values = dict(res.outcome.values, mu_0=res.outcome.values["mu_0"] + 1e-3)  # h_stop up past the 21 deg run
    tables = tuple(b.table for b in p.blocks)
    n_c = len(data["_c"]["mask"])  # the constraint rows come last (padded)
    fit_rows = np.asarray(_driver.Residuals(p.model, tables)(values, data))[-n_c:]
    post_rows = np.asarray(_driver.Residuals(seen["model"], tables)(values, data))[-n_c:]
    assert np.any(fit_rows > 0)
    np.testing.assert_allclose(post_rows, fit_rows * 250.0 / 1e4, rtol=1e-12)


@pytest.mark.parametrize("width", [0.0, -0.01, float("nan"), float("inf"), "0.01"])
def test_bad_cutoff_width_is_a_data_error(width):
    from granjax import DataError
    from granjax.scene import _posterior

    class R:
        outcome = types.SimpleNamespace(problem=None)

    with pytest.raises(DataError, match="cutoff width"):
        _posterior.attach_posterior(R(), cutoff_width=width)
