"""Geometry checks with physics behind them, and messages in the file's own terms (issue 40):
too few layers, flowing thicknesses against h_stop, the rising-profile advice that loads, the
file's column names in every per-cell message, the radians threshold, a plot.x that varies
within a run, a title line with a comma, and validate printing the notes a fit gives."""

import re
from pathlib import Path

import numpy as np
import pytest

from granjax.cli import main
from granjax.scene._load import load_scene
from granjax.scene.kinds.couette import LAYERS_TOO_FEW
from granjax.scene.kinds.incline import ANGLE_RADIANS, THICKNESS_VS_STOP

ROOT = Path(__file__).resolve().parents[1]
COUETTE = ('scene = "couette"\n[units]\nlength = "mm"\nvelocity = "mm/s"\nbead_diameter = {bd}\n'
           '[data.velocity]\npath = "piv.csv"\ncolumns = {{ y = "{pos}", v = "u_mm_s", v_err = "u_err" }}\n')


def _run(argv, capsys):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, " ".join(cap.err.split()), cap.out


def _piv(folder: Path, *, pos="depth_mm", rising=False, bd=2.0, rows=20, step=2.0, title=None):
    """A PIV profile of ``rows`` positions ``step`` mm apart, decaying away from the moving wall
    at position 0 (``rising``: positions counted from the other wall, 4 .. 40 mm)."""
    y = np.arange(rows) * step
    v = 40.0 * np.exp(-y / 2.0 / 1.5) + 0.01
    z = (y.max() + 2.0 - y) if rising else y  # rising: the moving wall at z = 40
    lines = [f"{pos},u_mm_s,u_err"] + [f"{a:g},{b:.6g},{0.05 + 0.03 * b:.6g}" for a, b in zip(z, v)]
    (folder / "piv.csv").write_text(((title + "\n") if title else "") + "\n".join(lines) + "\n")
    (folder / "scene.toml").write_text(COUETTE.format(bd=bd, pos=pos))
    return folder / "scene.toml"


@pytest.mark.parametrize("bd, refused", [(20.0, True), (38.0 / (LAYERS_TOO_FEW - 0.1), True),
                                         (38.0 / LAYERS_TOO_FEW, False), (2.0, False)])
def test_too_few_layers_is_refused(bd, refused, tmp_path, capsys):
    """A 38 mm profile read with a 20 mm bead spans 1.9 layers: exit 2 naming
    units.bead_diameter, its value and unit and the extent in layers; from 3 layers on it loads."""
    rc, err, _ = _run(["validate", _piv(tmp_path, bd=bd)], capsys)
    assert rc == (2 if refused else 0), err
    if refused:
        span = 38.0 / bd
        assert f"units.bead_diameter = {bd:g} mm" in err and f"span {span:.3g} layer(s)" in err
        assert "depth_mm from 0 to 38 mm" in err and f"at least {LAYERS_TOO_FEW:g} layers" in err


def test_three_layers_counted_without_rounding_error(tmp_path, capsys):
    """0, 0.1, 0.2, 0.3 mm with a 0.1 mm bead span 3 layers (0.3 / 0.1 is 2.9999999999999996)."""
    (tmp_path / "v.csv").write_text("y_mm,u\n0,1.0\n0.1,0.5\n0.2,0.25\n0.3,0.12\n")
    (tmp_path / "s.toml").write_text('scene = "couette"\nfidelity = "one_sided"\n[units]\nlength = "mm"\n'
                                     'bead_diameter = 0.1\n[data.velocity]\npath = "v.csv"\n'
                                     'columns = { y = "y_mm", v = "u" }\n')
    rc, err, _ = _run(["validate", tmp_path / "s.toml"], capsys)
    assert rc == 0, err


def test_a_short_density_table_beside_a_long_velocity_one_loads(tmp_path, capsys):
    """One bead diameter converts every table: the scene's widest table decides (with a shared
    lam the velocity fixes it), so a density table over 2.5 layers beside a velocity table over
    11 loads, in mm as in layers; both short: refused, naming the widest."""
    vel = "y_mm,u\n" + "".join(f"{2 * i:g},{40 * np.exp(-i / 2):.6g}\n" for i in range(12))
    den = "y_mm,rho\n" + "".join(f"{2 * i:g},{0.55 + 0.02 * i:.4g}\n" for i in (0, 0.5, 1, 1.5, 2, 2.5))
    (tmp_path / "v.csv").write_text(vel)
    (tmp_path / "d.csv").write_text(den)
    scene = ('scene = "couette"\nfidelity = "one_sided"\n[units]\nlength = "mm"\nbead_diameter = 2.0\n'
             '[data.velocity]\npath = "v.csv"\ncolumns = { y = "y_mm", v = "u" }\n'
             '[data.density]\npath = "d.csv"\ncolumns = { y = "y_mm" }\n')
    (tmp_path / "s.toml").write_text(scene)
    rc, err, _ = _run(["validate", tmp_path / "s.toml"], capsys)
    assert rc == 0, err
    (tmp_path / "s.toml").write_text(scene.replace("bead_diameter = 2.0", "bead_diameter = 10.0"))
    rc, err, _ = _run(["validate", tmp_path / "s.toml"], capsys)
    assert rc == 2 and "span 2.2 layer(s)" in err and "(the scene's widest table)" in err, err


def test_no_bundled_scene_spans_too_few_layers():
    """The threshold trips no bundled fit: every fits/ scene loads (the scan of a checkout found
    the smallest Couette extent there far above LAYERS_TOO_FEW)."""
    for scene in sorted((ROOT / "fits").glob("*/scene.toml")):
        sc = load_scene(scene)
        for t in sc.tables.values():
            if "n" in t.columns and sc.kind == "couette":
                assert np.ptp(t["n"]) >= LAYERS_TOO_FEW, scene


H_STOP = "theta_deg,h_stop_mm\n21,8.9\n22,4.2\n24,2.6\n26,1.7\n28,1.1\n30,0.7\n"
RUNS = [(23.0, 5.0, 0.12), (25.0, 4.0, 0.15), (27.0, 3.0, 0.18), (29.0, 2.5, 0.21)]


def _incline(folder: Path, runs, scale=1.0):
    (folder / "h_stop.csv").write_text(H_STOP)
    (folder / "flow.csv").write_text("theta_deg,h_mm,u_m_s\n" + "".join(
        f"{t},{h * scale:g},{u}\n" for t, h, u in runs))
    (folder / "scene.toml").write_text(
        'scene = "incline"\nxi_family = "rational"\n[units]\nlength = "mm"\nvelocity = "m/s"\n'
        '[data.flow]\npath = "flow.csv"\ncolumns = { h = "h_mm", u = "u_m_s" }\n'
        '[data.h_stop]\npath = "h_stop.csv"\ncolumns = { h_stop = "h_stop_mm" }\n')
    return folder / "scene.toml"


def test_flowing_thickness_against_h_stop(tmp_path, capsys):
    """h in mm divided by 1000 beside an h_stop table in mm, no bead_diameter: exit 2 naming the
    file's column; runs thinner than the h_stop at a steeper angle: a note that validate prints."""
    rc, err, out = _run(["validate", _incline(tmp_path, RUNS)], capsys)
    assert rc == 0 and "note" not in out, out
    rc, err, _ = _run(["validate", _incline(tmp_path, RUNS, scale=1e-3)], capsys)
    assert rc == 2 and "flow.csv, column 'h_mm' (read as 'h')" in err
    assert f"more than {THICKNESS_VS_STOP[0]:g} times thinner than that h_stop" in " ".join(err.split())
    assert "(4 run(s) with an h_stop measured" in " ".join(err.split()), err
    assert "h_mm 0.0025-0.005 mm; h_stop_mm 0.7-8.9 mm" in err
    # just above the factor: loads, with a note (validate prints it, exit 0)
    rc, err, out = _run(["validate", _incline(tmp_path, RUNS, scale=1.01 / THICKNESS_VS_STOP[0])], capsys)
    assert rc == 0 and "note: flow: 4 of 4 run(s) thinner than the h_stop" in " ".join(out.split()), out
    # one run at 23 degrees thinner than h_stop at 24 degrees (2.6 mm): a note on that run only
    rc, err, out = _run(["validate", _incline(tmp_path, [(23.0, 2.0, 0.1)] + RUNS[1:])], capsys)
    assert rc == 0 and "1 of 4 run(s) thinner" in " ".join(out.split()) and "down to 0.769 h_stop" in out
    # stopped runs (u <= 0) lie at or below their h_stop: not compared, neither refused nor noted
    stopped = [(22.0, 0.0004, 0.0), (23.0, 0.0003, -0.001)]
    rc, err, out = _run(["validate", _incline(tmp_path, stopped + [(31.0, 2.0, 0.2), (32.0, 1.5, 0.25)])], capsys)
    assert rc == 0 and "note" not in out, (err, out)
    rc, err, out = _run(["validate", _incline(tmp_path, stopped + RUNS)], capsys)
    assert rc == 0 and "note" not in out, (err, out)
    # runs steeper than every h_stop angle have no bound: nothing to say
    rc, err, out = _run(["validate", _incline(tmp_path, [(31.0, 0.001, 0.2), (32.0, 0.002, 0.2)])], capsys)
    assert rc == 0 and "note" not in out


def _suggested(err: str) -> dict:
    """The ``data.velocity.<key> = { ... }`` assignments a message suggests, as TOML lines."""
    return dict(re.findall(r"data\.velocity\.(columns|y) = (\{[^{}]*\})", err))


def _with(scene: Path, keys: dict):
    text = scene.read_text()
    if "columns" in keys:
        text = re.sub(r"columns = \{[^{}]*\}\n", "", text)
    text = re.sub(r"\ny = \{[^{}]*\}", "", text)
    scene.write_text(text + "".join(f"{k} = {v}\n" for k, v in keys.items()))
    return scene


def test_rising_profile_advice_names_the_file_and_loads(tmp_path, capsys):
    scene = _piv(tmp_path, pos="z_mm", rising=True)
    rc, err, _ = _run(["validate", scene], capsys)
    assert rc == 2 and "piv.csv, column 'z_mm'" in err and "}}" not in err
    assert "column 'v'" not in err and "median u_mm_s" in err
    fix = _suggested(err)
    assert fix == {"y": '{ column = "z_mm", wall_at = 40 }'}
    # the advice loads as given (beside the y alias), and the profile then decays from n = 0
    sc = load_scene(_with(scene, fix))
    t = sc.tables["velocity"]
    assert t["n"].min() == 0 and np.all(np.diff(t["v"][np.argsort(t["n"])]) < 0)
    # the transform given with the wrong end: the message says so, and names the other end
    _with(scene, {"y": '{ column = "z_mm", wall_at = 0 }'})
    rc, err, _ = _run(["validate", scene], capsys)
    assert rc == 2 and "counts the layers from z_mm = 0 (wall_at), which looks like the stationary" in err
    assert "give wall_at = 40" in err and "Are the positions" not in err


@pytest.mark.parametrize("units", ["", '[units]\nlength = "mm"\nbead_diameter = 2.0\n'])
def test_rising_table_of_layers_gets_advice_that_loads(units, tmp_path, capsys):
    n = np.arange(20)
    v = 40.0 * np.exp(-(19 - n) / 1.5) + 0.01
    (tmp_path / "n.csv").write_text("n,v,v_err\n" + "".join(f"{a},{b:.6g},0.05\n" for a, b in zip(n, v)))
    scene = tmp_path / "scene.toml"
    scene.write_text('scene = "couette"\n' + units + '[data.velocity]\npath = "n.csv"\n')
    rc, err, _ = _run(["validate", scene], capsys)
    assert rc == 2 and "n.csv, column 'n'" in err and "}}" not in err
    fix = _suggested(err)
    assert fix["columns"] == '{ y = "n" }' and fix["y"].startswith('{ column = "n", wall_at = 19')
    sc = load_scene(_with(scene, fix))
    np.testing.assert_array_equal(np.sort(sc.tables["velocity"]["n"]), n)  # the same layers, reversed
    # y = { column = "n" } alone is refused, and the message says what loads
    scene.write_text('scene = "couette"\n' + units + '[data.velocity]\npath = "n.csv"\n'
                     'y = { column = "n", wall_at = 19 }\n')
    rc, err, _ = _run(["validate", scene], capsys)
    assert rc == 2 and "drop one of the two" in err and 'data.velocity.columns = { y = "n" } with this y' in err


def test_messages_name_the_files_own_column(tmp_path, capsys):
    scene = _piv(tmp_path)
    text = (tmp_path / "piv.csv").read_text().splitlines()
    cells = text[4].split(",")
    text[4] = ",".join([cells[0], "abc", cells[2]])
    (tmp_path / "piv.csv").write_text("\n".join(text) + "\n")
    rc, err, _ = _run(["validate", scene], capsys)
    assert rc == 2 and "row 4, column 'u_mm_s' (read as 'v'): value 'abc' is not a number" in err
    # an error bar out of range, and a duplicate position (layers from depth_mm)
    text[4] = ",".join(cells[:2] + ["-1"])
    (tmp_path / "piv.csv").write_text("\n".join(text) + "\n")
    rc, err, _ = _run(["validate", scene], capsys)
    assert rc == 2 and "row 4, column 'u_err' (read as 'v_err'): error bar -1 must be > 0" in err
    text[4] = ",".join(text[3].split(",")[:1] + cells[1:])
    (tmp_path / "piv.csv").write_text("\n".join(text) + "\n")
    rc, err, _ = _run(["validate", scene], capsys)
    assert rc == 2 and "column 'depth_mm' (read as 'n')" in err and "duplicate layer" in err
    # an incline table: the thin-layer check names h_mm
    (tmp_path / "scene.toml").write_text(_incline(tmp_path, RUNS).read_text().replace(
        'velocity = "m/s"\n', 'velocity = "m/s"\nbead_diameter = 2.0\n'))
    (tmp_path / "flow.csv").write_text((tmp_path / "flow.csv").read_text() + "30,0.6,0.1\n")
    rc, err, _ = _run(["validate", tmp_path / "scene.toml"], capsys)
    assert rc == 2 and "row 5, column 'h_mm' (read as 'h'): thickness 0.6 mm" in err


def test_radians_threshold_is_one_number(tmp_path, capsys):
    """Code, message and README give the same threshold, ANGLE_RADIANS (1.6: pi/2 = 1.571)."""
    runs = [(np.radians(t), h, u) for t, h, u in RUNS]
    rc, err, _ = _run(["validate", _incline(tmp_path, runs)], capsys)
    assert rc == 2 and f"every angle is below {ANGLE_RADIANS:g}" in err and "degrees (largest" not in err
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert "below 2 degrees" not in readme
    assert readme.count(f"all below {ANGLE_RADIANS:g}") == 2  # the Units paragraph and the geometry checks


def test_plot_x_that_varies_within_a_run_is_refused(tmp_path, capsys):
    rows = ["run,depth_mm,u_mm_s,wall_speed_mm_s,frame"]
    for k, run in enumerate(["R01", "R02", "R03"]):
        rows += [f"{run},{2 * i},{(10 + k) * np.exp(-i / 1.5) + 0.01:.6g},{10 + k},{20 * k + i}" for i in range(8)]
    (tmp_path / "c.csv").write_text("\n".join(rows) + "\n")
    base = ('scene = "couette"\nfidelity = "symmetric"\n[units]\nlength = "mm"\nvelocity = "mm/s"\n'
            'bead_diameter = 2.0\n[data.velocity]\npath = "c.csv"\n'
            'columns = { profile_id = "run", y = "depth_mm", v = "u_mm_s" }\n[plot]\n')
    scene = tmp_path / "scene.toml"
    scene.write_text(base + 'x = "wall_speed_mm_s"\n')
    assert _run(["validate", scene], capsys)[0] == 0
    scene.write_text(base + 'x = "frame"\n')
    out = tmp_path / "out"
    rc, err, _ = _run(["fit", scene, "--out", out], capsys)
    assert rc == 2 and not out.exists()
    assert "key plot.x: column 'frame' of table 'velocity' varies within profile 'R01'" in err
    assert "(wall_speed_mm_s)" in err  # the per-run column that would do


@pytest.mark.parametrize("title", ["PIV run 12, camera A", "PIV run 12"])
def test_title_line_above_the_header(title, tmp_path, capsys):
    rc, err, _ = _run(["validate", _piv(tmp_path, title=title)], capsys)
    assert rc == 2 and "row 1" in err and "is it a title above the header?" in err


def test_a_short_data_row_is_no_title(tmp_path, capsys):
    (tmp_path / "piv.csv").write_text("depth_mm,u_mm_s\n0,1,2\n2,0.5\n4,0.2\n")
    (tmp_path / "scene.toml").write_text(COUETTE.format(bd=0.5, pos="depth_mm").replace(', v_err = "u_err"', ""))
    rc, err, _ = _run(["validate", tmp_path / "scene.toml"], capsys)
    assert rc == 2 and "row 1: has 3 field(s) where the header has 2" in err and "title" not in err


def test_validate_prints_the_notes_a_fit_gives(tmp_path, capsys):
    """bead_diameter = 0.05 mm: a 38 mm profile of 760 layers, a note (not an error) that
    validate prints as the fit's report does, exit 0; the note is the scene's, made once."""
    scene = _piv(tmp_path, bd=0.05)
    rc, err, out = _run(["validate", scene], capsys)
    notes = load_scene(scene).notes
    assert rc == 0 and any("spans 760 layers" in n for n in notes)
    for n in notes:
        assert f"note: {n}" in out
