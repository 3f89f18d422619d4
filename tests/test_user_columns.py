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
from granjax.plot import render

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
    # model.csv: the distance from the moving wall in mm beside the layer
    np.testing.assert_allclose(res.curves["model"]["y"], res.curves["model"]["n"] * BEAD, rtol=1e-15)
    # the regime figure against the distance in mm (and its square), the layers on top axes
    from granjax.plot import scene_figures

    regime = {fd.stem: fd for fd in scene_figures(res)}["couette_regime"]
    assert [p.xlabel for p in regime.panels] == ["distance y from the moving wall (mm)", "y² (mm²)"]
    assert [p.layer_axis[0] for p in regime.panels] == [BEAD, BEAD ** 2]
    data = [s for s in regime.series if s.name == "data (v > 0)"]
    np.testing.assert_allclose(data[0].x, BEAD * n, rtol=1e-15)
    np.testing.assert_allclose(data[1].x, (BEAD * n) ** 2, rtol=1e-15)
    fig = render(regime)
    assert [a.get_xlabel() for a in fig.axes] == ["distance y from the moving wall (mm)", "y² (mm²)"]
    assert [c.get_xlabel() for a in fig.axes for c in a.child_axes] == ["layer n", "layer n²"]
    # a scene in layers has no second unit to give
    layers = granjax.fit_scene({**scene, "units": {}}, data={"velocity": frame.assign(y=n)}, progress=False)
    assert layers.parameters["lam"].length_unit is None and "value_length" not in layers.to_dict()["parameters"]["lam"]
    assert "y" not in layers.curves["model"]
    regime = {fd.stem: fd for fd in scene_figures(layers)}["couette_regime"]
    assert [p.xlabel for p in regime.panels] == ["n (layers)", "n² (layers²)"]
    assert [p.layer_axis for p in regime.panels] == [None, None]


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
    np.testing.assert_array_equal(lam["y"], prof["lam_length"])  # in the scene's mm, not in layers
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


def test_couette_batch_lengths_and_per_run_numbers_in_the_users_terms(tmp_path):
    """A campaign in mm (issue 40 item 2): profiles.csv and result.json's batch give every length
    (lam, lam_star, depth_*) in mm too (``X_length``, ``X_length_err``: the layers times the bead
    diameter), a per-run column of numbers stays numbers, model.csv has the distance y in mm, the
    summary figure draws the lengths in mm (layers on a right axis) and every profile's panel has
    its run's title."""
    import json

    from granjax.plot import scene_figures

    truth = _campaign(tmp_path)
    scene = tmp_path / "scene.toml"
    scene.write_text(scene.read_text() + '[plot]\nx = "wall_speed_mm_s"\n')
    out = tmp_path / "out"
    assert cli_main(["fit", str(scene), "--out", str(out), "--no-plots", "-q"]) == 0
    prof = pd.read_csv(out / "profiles.csv")
    batch = json.loads((out / "result.json").read_text())["batch"]
    cols = list(prof.columns)
    for name in ("lam", "lam_star", "depth_e", "depth_half", "depth_percent"):
        # beside the value in layers, in the order value, error, length, its error
        i = cols.index(name)
        assert cols[i:i + 4] == [name, name + "_err", name + "_length", name + "_length_err"]
        np.testing.assert_allclose(prof[name + "_length"], prof[name] * BEAD, rtol=1e-15)
        np.testing.assert_allclose(prof[name + "_length_err"], prof[name + "_err"] * BEAD, rtol=1e-15)
        assert [b[name + "_length"] for b in batch] == pytest.approx(list(prof[name + "_length"]), rel=1e-15)
    assert "log_v0_length" not in cols and "v0_length" not in cols and "s_length" not in cols
    # the wall speeds as numbers in result.json (the file wrote "40", "120", "75.5"), ids as read
    assert sorted(b["wall_speed_mm_s"] for b in batch) == sorted(truth.values())
    assert all(isinstance(b["wall_speed_mm_s"], float) for b in batch)
    assert [b["run"] for b in batch] == [b["profile_id"] for b in batch]
    model = pd.read_csv(out / "model.csv")
    np.testing.assert_allclose(model["y"], model["n"] * BEAD, rtol=1e-15)
    # the figures, from the same result
    res = granjax.fit_scene(scene, progress=False)
    figs = {fd.stem: fd for fd in scene_figures(res)}
    summary = figs["profiles_summary"]
    panels = {p.name: p for p in summary.panels}
    assert panels["lam"].ylabel == "lam (mm)" and panels["lam"].layer_y == BEAD
    assert panels["depth_e"].ylabel == "depth_e (mm)"
    assert panels["log_v0"].ylabel == "log_v0 (ln of v0 in mm/s)" and panels["log_v0"].layer_y is None
    assert not any(n.endswith("_length") for n in panels)
    lam = next(s for s in summary.series if s.panel == "lam")
    np.testing.assert_array_equal(lam.y, res.profiles["lam_length"])
    np.testing.assert_array_equal(lam.y_err, res.profiles["lam_length_err"])
    fig = render(summary)
    ax = fig.axes[[p.name for p in summary.panels].index("lam")]
    assert ax.get_ylabel() == "lam (mm)"
    assert any(a.get_ylabel() == "layers" for a in ax.child_axes)
    shown = figs["couette_profiles"]
    assert [p.title for p in shown.panels] == [str(i) for i in res.profiles["profile_id"]]
    titles = [a.get_title() for a in render(shown).axes]
    assert titles == [str(i) for i in res.profiles["profile_id"]]


def _pouliquen_chute(folder: Path) -> Path:
    """Flow runs on Pouliquen's law at 12 angles (24, 29 and 30 degrees among them, whose
    degrees(radians(x)) is not x) and an h_stop table, in mm, read from CSV files."""
    import math

    rng = np.random.default_rng(3)
    mu1, mu2, L, beta = math.tan(math.radians(20)), math.tan(math.radians(34)), 4.0, 0.136
    angles = np.arange(21.0, 33.0)
    theta = np.repeat(angles, 3)
    t, ts = np.tan(np.radians(theta)), np.tan(np.radians(angles))
    hs = L * (mu2 - t) / (t - mu1)
    h = hs * rng.uniform(2.0, 6.0, theta.size)
    u = beta * h / hs * np.sqrt(9.81 * h) * (1 + 0.02 * rng.normal(size=theta.size))
    pd.DataFrame({"run": [f"r{i}" for i in range(theta.size)], "theta_deg": [f"{x:g}" for x in theta],
                  "h_mm": h, "u": u}).to_csv(folder / "flow.csv", index=False)
    pd.DataFrame({"theta_deg": angles, "h_stop_mm": L * (mu2 - ts) / (ts - mu1)}).to_csv(folder / "h_stop.csv",
                                                                                     index=False)
    (folder / "scene.toml").write_text(
        'scene = "incline"\n[units]\nlength = "mm"\nvelocity = "mm/s"\ng = 9.81\n'
        '[data.flow]\npath = "flow.csv"\ncolumns = { h = "h_mm" }\n'
        '[data.h_stop]\npath = "h_stop.csv"\ncolumns = { h_stop = "h_stop_mm" }\n')
    return folder / "scene.toml"


def test_incline_lengths_and_angles_in_the_users_terms(tmp_path):
    """Every length-like parameter has value_length/stderr_length, equal to value/stderr where it
    is in the scene's length unit already (one field name for every kind); the report does not
    repeat it; flow.csv and h_stop.csv give the file's own angles as theta_deg, with no
    theta_deg_data copy of the same values."""
    scene = _pouliquen_chute(tmp_path)
    res = granjax.fit_scene(scene, progress=False)
    res.validate()
    L = res.to_dict()["parameters"]["L"]
    assert L["unit"] == "mm" and L["length_unit"] == "mm"
    assert (L["value_length"], L["stderr_length"]) == (L["value"], L["stderr"])
    for name in ("mu_1", "mu_2", "beta"):
        assert "value_length" not in res.to_dict()["parameters"][name]
    assert "value_length" not in res.to_dict()["derived"]["beta_over_L"]  # 1/mm is not a length
    line = next(ln for ln in res.report().splitlines() if ln.strip().startswith("L = "))
    assert line.count("mm") == 1, line
    for table, path in (("flow", "flow.csv"), ("h_stop", "h_stop.csv")):
        frame = res.curves[table]
        raw = pd.read_csv(tmp_path / path)
        assert "theta_deg_data" not in frame, table
        np.testing.assert_array_equal(frame["theta_deg"], np.sort(raw["theta_deg"]) if table == "h_stop"
                                      else raw.set_index("run").loc[frame["run"], "theta_deg"])
    assert {24.0, 29.0, 30.0} <= set(res.curves["flow"]["theta_deg"].tolist())


def test_per_run_numbers_as_numbers_labels_as_read():
    from granjax.scene._build import _numeric

    obj = lambda *v: np.asarray(v, dtype=object)  # noqa: E731
    assert _numeric(obj("10", "20")).tolist() == [10, 20] and _numeric(obj("10", "20")).dtype.kind == "i"
    assert _numeric(obj("10", "75.5")).tolist() == [10.0, 75.5]
    for kept in (obj("007", "010"), obj("R01", "R02"), obj("2024-05-01", "2024-05-02"), obj("10", "")):
        assert _numeric(kept).tolist() == kept.tolist()


def test_a_per_run_column_granjax_also_writes_is_not_repeated_with_the_same_values(tmp_path):
    """profiles.csv: a per-run user column under a name granjax writes too (an incline run's
    theta_deg and h, read as is) is left out where granjax's column holds the same values, and
    kept with the suffix _data where it holds others."""
    from granjax.scene import load_scene
    from granjax.scene._build import per_run_columns

    truth = _campaign(tmp_path)
    table = load_scene(tmp_path / "scene.toml").tables["velocity"]
    ids = list(truth)
    same = {"wall_speed_mm_s": np.asarray([truth[i] for i in ids])}
    got = per_run_columns(ids, [table], same)
    assert "wall_speed_mm_s" not in got and "wall_speed_mm_s_data" not in got and got["run"].tolist() == ids
    other = {"wall_speed_mm_s": np.asarray([truth[i] for i in ids]) * 2}
    got = per_run_columns(ids, [table], other)
    assert got["wall_speed_mm_s_data"].tolist() == [truth[i] for i in ids]
