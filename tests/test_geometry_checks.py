"""Input checks of issue 40: a plot.x that varies within a run, a title line with a comma, and
validate printing the notes a fit gives."""

from pathlib import Path

import numpy as np
import pytest

from granjax.cli import main
from granjax.scene._load import load_scene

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
    assert "wall_speed_mm_s" in err  # the per-run column that would do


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
