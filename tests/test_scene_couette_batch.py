"""Couette scenes with a profile_id column: every profile fitted in one batch, one table back."""

import json

import numpy as np
import pandas as pd
import pytest

import granjax
from granjax import couette
from granjax.cli import main as cli_main

TRUTH = {"p1": (2.0, 0.8), "p2": (4.0, 1.5), "p3": (1.0, 3.0)}


def _table(seed=3):
    rng = np.random.default_rng(seed)
    frames = []
    for pid, (lam, ls) in TRUTH.items():
        n = np.arange(20)
        v = np.exp(couette.profile(n, lam=lam, lam_star=ls).log_v)
        err = 0.02 * v + 1e-4
        frames.append(pd.DataFrame({"profile_id": pid, "n": n, "v": v + err * rng.normal(size=n.size),
                                    "v_err": err}))
    return pd.concat(frames, ignore_index=True)


SCENE = {"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {"path": "velocity.csv"}}}


@pytest.fixture(scope="module")
def batch_result():
    return granjax.fit_scene(SCENE, data={"velocity": _table()})


def test_batch_table_one_row_per_profile(batch_result):
    b = batch_result.batch
    assert list(b["profile_id"]) == list(TRUTH)
    assert bool(b["converged"].all())
    for col in ("lam", "lam_err", "lam_star", "lam_star_err", "log_v0", "chi2", "aic", "bic"):
        assert col in b.columns
    # each profile's estimate is within 4 sigma of its truth
    for _, row in b.iterrows():
        lam, ls = TRUTH[row["profile_id"]]
        assert abs(row["lam"] - lam) < 4 * row["lam_err"]
        assert abs(row["lam_star"] - ls) < 4 * row["lam_star_err"]


def test_batch_equals_single_profile_fits(batch_result):
    df = _table()
    for pid in TRUTH:
        single = granjax.fit_scene(SCENE, data={"velocity": df[df["profile_id"] == pid].drop(columns="profile_id")})
        row = batch_result.batch.set_index("profile_id").loc[pid]
        for k in ("lam", "lam_star", "log_v0"):
            assert row[k] == pytest.approx(single.values[k], rel=1e-6)
            assert row[k + "_err"] == pytest.approx(single.stderr[k], rel=1e-4)


def test_batch_result_json_and_cli(tmp_path):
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
    assert (out / "couette_velocity_p1.png").exists()


def test_batch_missing_profile_in_second_table():
    df = _table()
    dens = pd.DataFrame({"profile_id": "p1", "n": np.arange(1, 10), "rho": 0.6 * (1 - 0.3 * np.exp(-np.arange(1, 10) / 2.0))})
    scene = {"scene": "couette", "fidelity": "one_sided",
             "data": {"velocity": {"path": "v.csv"}, "density": {"path": "rho.csv"}}}
    with pytest.raises(granjax.DataError, match="no rows for profile_id"):
        granjax.fit_scene(scene, data={"velocity": df, "density": dens})
