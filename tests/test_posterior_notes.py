"""The notes ``--posterior`` adds when r_hat says the chains disagree: a chain in another mode is
named (more draws do not cure it); slow mixing says to draw more; mixed chains get no note."""

import re

import numpy as np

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
