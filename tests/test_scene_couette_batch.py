"""Couette scenes with a profile_id column: every profile fitted in vmapped batches, one table back,
the fidelity chosen per profile, a status per profile."""

import json

import numpy as np
import pandas as pd
import pytest

import granjax
from granjax import couette
from granjax.cli import main as cli_main

TRUTH = {"p1": (2.0, 0.8), "p2": (4.0, 1.5), "p3": (1.0, 3.0)}


def _table(seed=3, truth=TRUTH, fidelity="one_sided", n=20, rel=0.02):
    rng = np.random.default_rng(seed)
    frames = []
    for pid, (lam, ls) in truth.items():
        nn = np.arange(n)
        v = np.exp(np.asarray(couette.profile(nn, lam=lam, lam_star=ls, fidelity=fidelity).log_v))
        err = rel * v + 1e-4
        frames.append(pd.DataFrame({"profile_id": pid, "n": nn, "v": v + err * rng.normal(size=n), "v_err": err}))
    return pd.concat(frames, ignore_index=True)


SCENE = {"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {"path": "velocity.csv"}}}


@pytest.fixture(scope="module")
def batch_result():
    return granjax.fit_scene(SCENE, data={"velocity": _table()})


@pytest.mark.slow
def test_batch_table_one_row_per_profile(batch_result):
    b = batch_result.batch
    assert list(b["profile_id"]) == list(TRUTH)
    assert bool(b["converged"].all()) and set(b["status"]) <= {"converged", "at_bound"}
    for col in ("lam", "lam_err", "lam_star", "lam_star_err", "log_v0", "chi2", "aic", "bic", "fidelity",
                "depth_half", "depth_half_err"):
        assert col in b.columns
    for _, row in b.iterrows():
        lam, ls = TRUTH[row["profile_id"]]
        assert abs(row["lam"] - lam) < 4 * row["lam_err"]
        assert abs(row["lam_star"] - ls) < 4 * row["lam_star_err"]


@pytest.mark.slow
def test_batch_equals_single_profile_fits(batch_result):
    df = _table()
    for pid in TRUTH:
        single = granjax.fit_scene(SCENE, data={"velocity": df[df["profile_id"] == pid].drop(columns="profile_id")})
        row = batch_result.batch.set_index("profile_id").loc[pid]
        for k in ("lam", "lam_star", "log_v0"):
            assert row[k] == pytest.approx(single.values[k], rel=1e-6)
            assert row[k + "_err"] == pytest.approx(single.stderr[k], rel=1e-4)


@pytest.mark.slow
def test_shuffled_batch_gives_identical_results(batch_result):
    df = _table().sample(frac=1.0, random_state=11)
    other = granjax.fit_scene(SCENE, data={"velocity": df})
    a, b = batch_result.profiles, other.profiles
    for c in a.names:
        assert np.array_equal(a[c], b[c]), c


def test_batch_result_json_cli_and_summary_figure(tmp_path):
    _table().to_csv(tmp_path / "velocity.csv", index=False)
    (tmp_path / "scene.toml").write_text(
        'scene = "couette"\nfidelity = "one_sided"\n[data.velocity]\npath = "velocity.csv"\n')
    out = tmp_path / "out"
    code = cli_main(["fit", str(tmp_path / "scene.toml"), "--out", str(out), "--no-progress", "-q"])
    assert code == 0
    res = json.loads((out / "result.json").read_text())
    assert len(res["batch"]) == 3 and res["options"]["n_profiles"] == 3
    prof = pd.read_csv(out / "profiles.csv")
    assert list(prof["profile_id"]) == list(TRUTH)
    assert (out / "couette_profiles.png").exists()
    shown = pd.read_csv(out / "couette_profiles.csv")
    vel = pd.read_csv(out / "velocity.csv")
    for pid in TRUTH:  # every profile's panel holds its data points as velocity.csv has them
        pts = shown[(shown["panel"] == f"profile {pid}") & (shown["series"] == "data")]
        mine = vel[vel["profile_id"].astype(str) == str(pid)]
        np.testing.assert_array_equal(pts["y"].to_numpy(), mine["v"].to_numpy())
    summary = pd.read_csv(out / "profiles_summary.csv")
    lam = summary[summary["series"] == "lam"]
    np.testing.assert_array_equal(lam["y"], prof["lam"])
    np.testing.assert_array_equal(lam["y_err"], prof["lam_err"])


@pytest.mark.slow
def test_fidelity_is_chosen_per_profile():
    """One profile without a symmetric solution must not force one_sided on the others."""
    truth = {"strong": (3.0, 3.0), "weak": (5.0, 0.3)}
    df = _table(seed=4, truth=truth, fidelity="symmetric", n=14, rel=0.01)
    r = granjax.fit_scene({"scene": "couette", "fidelity": "auto", "data": {"velocity": {}}}, data={"velocity": df},
                          progress=False)
    b = r.batch.set_index("profile_id")
    assert set(b["fidelity"]) <= {"one_sided", "symmetric", "coupled"}
    assert b.loc["strong", "fidelity"] != "one_sided"  # strong coupling: the recursion matters
    assert b.loc["weak", "fidelity"] == "one_sided"  # weak coupling: the fidelities agree, the cheapest stays
    assert r.options["fidelity_counts"] and sum(r.options["fidelity_counts"].values()) == 2


def test_batch_missing_profile_in_second_table():
    df = _table()
    dens = pd.DataFrame({"profile_id": "p1", "n": np.arange(1, 10), "rho": 0.6 * (1 - 0.3 * np.exp(-np.arange(1, 10) / 2.0))})
    scene = {"scene": "couette", "fidelity": "one_sided",
             "data": {"velocity": {"path": "v.csv"}, "density": {"path": "rho.csv"}}}
    with pytest.raises(granjax.DataError, match="no rows for profile_id"):
        granjax.fit_scene(scene, data={"velocity": df, "density": dens})


@pytest.mark.slow
def test_chunks_in_threads_are_bit_for_bit_one_at_a_time(monkeypatch):
    """On a CPU the chunks of a batch run in as many threads as there are cores
    (``granjax._threads.workers``); 70 profiles are five chunks of 16. The table is bit for bit
    the one of the chunks run one after another."""
    from granjax.scene import _driver

    rng = np.random.default_rng(5)
    truth = {f"q{i:02d}": (float(rng.uniform(1, 5)), float(rng.uniform(0.5, 3))) for i in range(70)}
    df = _table(seed=8, truth=truth)
    monkeypatch.setattr(_driver, "workers", lambda n, mesh=None: min(2, n))
    threaded = granjax.fit_scene(SCENE, data={"velocity": df}).batch
    monkeypatch.setattr(_driver, "workers", lambda n, mesh=None: 1)
    serial = granjax.fit_scene(SCENE, data={"velocity": df}).batch
    assert len(serial) == 70
    for c in serial.columns:
        assert np.array_equal(threaded[c].to_numpy(), serial[c].to_numpy()), c


def test_single_fits_compile_quick_and_batches_do_not(monkeypatch):
    """A single fit's solver and post program ask for XLA's quick compile (they run for
    milliseconds); a batch's vmapped programs (its solver's two halves and its post program)
    keep XLA's defaults (they run long: see granjax._cache.QUICK_COMPILE_CPU)."""
    from granjax import _cache

    seen = set()
    real = _cache.Program.executable

    def spy(self, *args):
        seen.add((self.name, self.quick_compile, str(self._options)))
        return real(self, *args)

    monkeypatch.setattr(_cache.Program, "executable", spy)
    df = _table(truth=dict(list(TRUTH.items())[:2]))
    granjax.fit_scene(SCENE, data={"velocity": df})
    granjax.fit_scene(SCENE, data={"velocity": df[df["profile_id"] == "p1"].drop(columns="profile_id")})
    quick = str(_cache.QUICK_COMPILE_CPU)
    assert seen == {("solve-batch", False, "None"), ("finish-batch", False, "None"), ("post-batch", False, "None"),
                    ("solve", True, quick), ("post", True, quick)}, seen


@pytest.mark.slow
def test_coupled_batch_starts_where_the_coupled_closure_has_a_solution(monkeypatch):
    """A batch asking for ``coupled`` starts each profile from its symmetric optimum; where the
    coupled closure has no solution there (p_hard: data of the coupled model with lam_star near
    2, whose symmetric optimum has a larger lam_star), the fit continues from that optimum with a
    smaller lam_star (``_couette._continuation``) and converges to the generating values, without
    the multistart grid."""
    from granjax.scene.kinds.couette import _model as _couette

    truth = {"p_easy": (4.0, 0.8), "p_hard": (3.2, 1.95)}
    table = _table(seed=5, truth=truth, fidelity="coupled", n=23, rel=0.03)
    seen = []
    real_cont = _couette._continuation

    def spy(probs, previous, outs, *args):
        seen.extend(p.pid for p, o in zip(probs, outs) if not (o.converged and o.exists))
        return real_cont(probs, previous, outs, *args)

    monkeypatch.setattr(_couette, "_continuation", spy)
    res = granjax.fit_scene(dict(SCENE, fidelity="coupled"), data={"velocity": table})
    b = res.batch.set_index("profile_id")
    assert seen == ["p_hard"]
    sym = granjax.fit_scene(dict(SCENE, fidelity="symmetric"),
                            data={"velocity": table[table["profile_id"] == "p_hard"].drop(columns="profile_id")})
    with pytest.raises(granjax.NoSolutionError):  # the premise: no coupled solution at the symmetric optimum
        couette.profile(np.arange(23), lam=sym.values["lam"], lam_star=sym.values["lam_star"], fidelity="coupled")
    for pid, (lam, ls) in truth.items():
        row = b.loc[pid]
        assert row["fidelity"] == "coupled" and row["status"] == "converged", row["status"]
        assert abs(row["lam"] - lam) < 4 * row["lam_err"] and abs(row["lam_star"] - ls) < 4 * row["lam_star_err"]
