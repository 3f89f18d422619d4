"""The user's own columns in every output table (issue 40, item 2): positions in their unit and
name, run ids as written, per-point and per-run columns passed through untouched, aligned with
granjax's rows whatever the file's row order or filter."""

import csv
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import granjax
from granjax import couette
from granjax.cli import main as cli_main

HERE = Path(__file__).resolve().parent
BEAD = 1.5


def _campaign(folder: Path) -> dict:
    """Three runs in mm, rows shuffled, a wall speed per run, a per-point frame number, a column
    named like one granjax writes (``residual``)."""
    rng = np.random.default_rng(11)
    rows, truth = [], {}
    for k, (lam, ls, wall) in enumerate([(3.0, 0.8, 40.0), (5.0, 1.2, 120.0), (2.0, 0.6, 75.5)]):
        n = np.arange(22)
        v = wall * np.exp(np.asarray(couette.profile(n, lam=lam, lam_star=ls, fidelity="one_sided").log_v))
        err = 0.03 * v + 1e-3
        obs = v + err * rng.standard_normal(len(n))
        truth[f"run-{k}"] = wall
        for i in n:
            rows.append({"run": f"run-{k}", "y_mm": f"{BEAD * i:.2f}", "u": repr(float(obs[i])),
                         "v_err": repr(float(err[i])), "wall_speed_mm_s": f"{wall:g}",
                         "frame": str(1000 * k + int(i)), "residual": "x"})
    order = rng.permutation(len(rows))
    with open(folder / "piv.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows[i] for i in order)
    (folder / "scene.toml").write_text(
        'scene = "couette"\nfidelity = "one_sided"\n[units]\nlength = "mm"\nvelocity = "mm/s"\n'
        f'bead_diameter = {BEAD}\n[data.velocity]\npath = "piv.csv"\n'
        'columns = { y = "y_mm", v = "u", profile_id = "run" }\nkeep = { frame = { max = 2015 } }\n')
    return truth


@pytest.mark.slow
def test_couette_batch_keeps_the_users_columns(tmp_path):
    truth = _campaign(tmp_path)
    assert cli_main(["fit", str(tmp_path / "scene.toml"), "--out", str(tmp_path / "out"), "--no-plots", "-q"]) == 0
    vel = pd.read_csv(tmp_path / "out" / "velocity.csv", dtype={"y_mm": str})
    # the user's columns, by their names, beside granjax's (v_err is theirs, v_err_used granjax's)
    for col in ("run", "y_mm", "u", "v_err", "wall_speed_mm_s", "frame", "residual_data"):
        assert col in vel.columns, col
    np.testing.assert_array_equal(vel["v_err"].to_numpy(float), vel["v_err_used"].to_numpy(float))
    assert (vel["residual_data"] == "x").all()
    # row by row: the user's position is granjax's layer times the bead diameter, their run id
    # is the profile id and their velocity is the fitted v, whatever the file's row order
    np.testing.assert_allclose(vel["y_mm"].astype(float), vel["n"] * BEAD, rtol=0, atol=1e-9)
    assert (vel["run"] == vel["profile_id"]).all()
    np.testing.assert_array_equal(vel["u"].to_numpy(float), vel["v"].to_numpy(float))
    assert set(vel["y_mm"]) >= {"0.00", "1.50"}  # as the user wrote them, not re-formatted
    # the keep filter (frame <= 2015) applies to the passed-through columns too
    assert vel["frame"].max() == 2015 and len(vel) == 22 + 22 + 16
    prof = pd.read_csv(tmp_path / "out" / "profiles.csv")
    assert list(prof["run"]) == list(prof["profile_id"])
    for pid, wall in truth.items():
        assert float(prof.set_index("profile_id").loc[pid, "wall_speed_mm_s"]) == wall
    # per-point columns are not per-run columns
    assert "frame" not in prof.columns and "y_mm" not in prof.columns


@pytest.mark.slow
def test_incline_flow_table_keeps_run_ids():
    scene = HERE.parent / "fits" / "dem_chute_flows" / "scene.toml"
    res = granjax.fit_scene(scene, progress=False)
    flow = res.curves["flow"].to_pandas()
    raw = pd.read_csv(scene.parent / "chute_flows.csv", comment="#")
    assert {"run", "ke_rel_change_last_30tau"} <= set(flow.columns)
    by_run = raw.set_index("run")
    for _, row in flow.iterrows():
        assert by_run.loc[row["run"], "h"] == pytest.approx(row["h"])
        assert by_run.loc[row["run"], "theta_deg"] == pytest.approx(row["theta_deg"])
    assert set(flow["run"]) == set(raw.loc[raw["u"] > 0, "run"])  # stopped runs (u = 0) are checked, not fitted


def test_couette_parameters_in_layers_also_in_the_scenes_length_unit():
    n = np.arange(20)
    v = 50 * np.exp(np.asarray(couette.profile(n, lam=4.0, lam_star=1.0, fidelity="one_sided").log_v))
    frame = pd.DataFrame({"y": BEAD * n, "v": v * (1 + 0.02 * np.sin(n)), "v_err": 0.02 * v + 1e-3})
    scene = {"scene": "couette", "fidelity": "one_sided",
             "units": {"length": "mm", "velocity": "mm/s", "bead_diameter": BEAD},
             "data": {"velocity": {"path": "v.csv"}}}
    res = granjax.fit_scene(scene, data={"velocity": frame}, progress=False)
    res.validate()
    for name in ("lam", "lam_star"):
        p = res.parameters[name]
        assert p.unit == "layers" and p.length_unit == "mm"
        assert p.value_length == pytest.approx(p.value * BEAD, rel=1e-15)
        assert p.stderr_length == pytest.approx(p.stderr * BEAD, rel=1e-15)
        assert res.to_dict()["parameters"][name]["value_length"] == pytest.approx(p.value * BEAD, rel=1e-15)
    assert res.parameters["log_v0"].length_unit is None
    assert f"{res.parameters['lam_star'].value_length:.6g}" in res.report()
    # a scene in layers has no second unit to give
    layers = granjax.fit_scene({**scene, "units": {}}, data={"velocity": frame.assign(y=n)}, progress=False)
    assert layers.parameters["lam"].length_unit is None and "value_length" not in layers.to_dict()["parameters"]["lam"]


@pytest.mark.slow
def test_couette_figures_in_the_scenes_length_unit(tmp_path):
    """The velocity figure's x axis is the distance from the moving wall in mm (the user's own
    positions), the layers on a top axis; the figure's data file holds the same numbers."""
    from granjax.plot import scene_figures

    truth = _campaign(tmp_path)
    res = granjax.fit_scene(tmp_path / "scene.toml", progress=False)
    assert set(truth) == set(res.profiles["profile_id"])
    figs = {fd.stem: fd for fd in scene_figures(res)}
    fd = figs["couette_profiles"]
    vel = res.curves["velocity"].to_pandas()
    for panel in fd.panels:
        assert panel.xlabel == "distance from the moving wall (mm)"
    data = [s for s in fd.series if s.name == "data"]
    x = np.concatenate([s.x for s in data])
    np.testing.assert_allclose(x, vel["y_mm"].astype(float), rtol=1e-12, atol=1e-12)


def test_batch_summary_against_a_per_run_column_and_a_wrong_name(tmp_path, capsys):
    truth = _campaign(tmp_path)
    scene = tmp_path / "scene.toml"
    scene.write_text(scene.read_text() + '[plot]\nx = "wall_speed_mm_s"\n')
    assert cli_main(["fit", str(scene), "--out", str(tmp_path / "out"), "-q"]) == 0
    summary = pd.read_csv(tmp_path / "out" / "profiles_summary.csv")
    prof = pd.read_csv(tmp_path / "out" / "profiles.csv")
    lam = summary[summary["series"] == "lam"]
    np.testing.assert_array_equal(lam["x"], prof["wall_speed_mm_s"])
    assert sorted(lam["x"]) == sorted(truth.values())
    np.testing.assert_array_equal(lam["y"], prof["lam"])
    # a name that is not a column: exit 2 before any fit, with the near miss named
    scene.write_text(scene.read_text().replace('x = "wall_speed_mm_s"', 'x = "wall_speed_mms"'))
    capsys.readouterr()
    assert cli_main(["fit", str(scene), "--out", str(tmp_path / "out2"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "plot.x" in err and "wall_speed_mm_s" in err and not (tmp_path / "out2").exists()


def _chute(folder: Path, rows, units='length = "mm"\nvelocity = "mm/s"\nbead_diameter = 2.0\n'):
    with open(folder / "flow.csv", "w") as f:
        f.write("run,theta_deg,h,u\n" + "".join(f"r{i},{t},{h},{u}\n" for i, (t, h, u) in enumerate(rows)))
    (folder / "scene.toml").write_text('scene = "incline"\nxi_family = "power"\n[units]\n' + units +
                                       '[data.flow]\npath = "flow.csv"\n')
    return folder / "scene.toml"


GOOD_RUNS = [(24.0, 20.0, 80.0), (26.0, 30.0, 150.0), (28.0, 24.0, 190.0), (25.0, 40.0, 160.0)]


def test_incline_geometry_checks(tmp_path, capsys):
    """Angles all below pi/2 read as radians and a flowing layer thinner than half a grain are
    exit 2 with the column named; an angle where steady flow is unusual is a note."""
    from granjax.scene._load import load_scene
    from granjax.scene.kinds.incline import ANGLE_PLAUSIBLE

    ok = load_scene(_chute(tmp_path, GOOD_RUNS))
    assert ok.tables["flow"].notes == []
    radians = [(np.radians(t), h, u) for t, h, u in GOOD_RUNS]
    assert cli_main(["validate", str(_chute(tmp_path, radians))]) == 2
    err = capsys.readouterr().err
    assert "theta_deg" in err and "radians" in err
    thin = GOOD_RUNS[:3] + [(25.0, 0.6, 10.0)]  # 0.6 mm of 2 mm beads
    assert cli_main(["validate", str(_chute(tmp_path, thin))]) == 2
    err = capsys.readouterr().err
    assert "bead_diameter" in err and "'h'" in err and "0.3 grain" in err
    steep = GOOD_RUNS + [(ANGLE_PLAUSIBLE[1] + 5, 30.0, 400.0)]
    notes = load_scene(_chute(tmp_path, steep)).tables["flow"].notes
    assert len(notes) == 1 and "1 row(s) with an angle outside" in notes[0]
    # in grain diameters (no bead_diameter needed) the same thin layer is refused too
    assert cli_main(["validate", str(_chute(tmp_path, [(t, h / 2, u) for t, h, u in thin],
                                            units='length = "d"\nvelocity = "sqrt(g d)"\n'))]) == 2
