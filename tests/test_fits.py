"""Every fits/ folder is fitted, its README states the numbers the fit gives, and every figure of
it shows exactly its tables (the data points, their error bars, the model there)."""

import re
from pathlib import Path

import numpy as np
import pytest

from granjax.demo import BEGIN, END, numbers_block
from granjax.plot import scene_figures
from granjax.scene import fit_scene

FITS = Path(__file__).resolve().parents[1] / "fits"
SCENES = sorted(p.parent.name for p in FITS.glob("*/scene.toml"))
_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


# the fits are shared by the tests of this module: make test runs a test file on one
# pytest-xdist worker (--dist loadfile), so each is computed once, not once per worker


@pytest.fixture(scope="module")
def results():
    return {}


def _fit(name, results):
    if name not in results:
        results[name] = fit_scene(FITS / name / "scene.toml", progress=False)
    return results[name]


@pytest.mark.parametrize("name", SCENES)
@pytest.mark.slow
def test_readme_numbers_are_the_fit(name, results):
    r = _fit(name, results)
    assert not r.failed, r.failure()
    text = (FITS / name / "README.md").read_text()
    assert BEGIN in text and END in text, f"fits/{name}/README.md has no numbers block"
    stated = text[text.index(BEGIN):text.index(END)]
    fitted = numbers_block(r)
    a = [float(x) for x in _NUMBER.findall(stated)]
    b = [float(x) for x in _NUMBER.findall(fitted)]
    assert len(a) == len(b), f"README of {name} and the fit differ:\n{stated}\n----\n{fitted}"
    np.testing.assert_allclose(a, b, rtol=2e-3, atol=1e-12, err_msg=f"fits/{name}: README numbers differ from the fit")
    assert "../" not in text  # the repository is self-contained: no path leaves it


def _series(fd, name):
    s = [s for s in fd.series if s.name == name]
    assert s, (fd.stem, name, [x.name for x in fd.series])
    return s[0]


@pytest.mark.parametrize("name", SCENES)
@pytest.mark.slow
def test_figures_show_the_tables(name, results):
    r = _fit(name, results)
    figs = {fd.stem: fd for fd in scene_figures(r)}
    c = r.curves
    assert figs, name
    for stem, fd in figs.items():
        for s in fd.series:
            assert len(s.x) == len(s.y)
    if "couette_velocity" in figs:
        d = _series(figs["couette_velocity"], "data")
        units = r.options["units"]  # x in the scene's length unit where it has one (issue 40)
        bead = float(units["bead_diameter"]) if units.get("length", "d") != "d" and "bead_diameter" in units else 1.0
        np.testing.assert_allclose(d.x, c["velocity"]["n"] * bead, rtol=1e-15, atol=0)
        if bead != 1.0:
            assert f"({units['length']})" in figs["couette_velocity"].panels[1].xlabel
            assert figs["couette_velocity"].panels[0].layer_axis == (bead, units["length"])
        np.testing.assert_array_equal(d.y, c["velocity"]["v"])
        np.testing.assert_array_equal(d.y_err, c["velocity"]["v_err_used"])
        band = [s for s in figs["couette_velocity"].series if s.style == "band"][0]
        assert np.isfinite(band.y_err).all()  # a band on the fitted curve
        assert r.options["fidelity"] in band.name  # the fitted fidelity, not another
        assert "arbitrary" in figs["couette_velocity"].panels[0].ylabel or \
            r.options["units"]["velocity"] in figs["couette_velocity"].panels[0].ylabel
    if "incline_collapse" in figs and "flow" in c:
        fd = figs["incline_collapse"]
        pts = [s for s in fd.series if s.name.startswith("flow runs")]
        x = np.concatenate([s.x for s in pts])
        y = np.concatenate([s.y for s in pts])
        e = np.concatenate([s.y_err for s in pts])
        order = np.lexsort((y, x))
        ref = np.lexsort((c["flow"]["Fr"], c["flow"]["h_over_h_stop"]))
        np.testing.assert_allclose(x[order], c["flow"]["h_over_h_stop"][ref], rtol=1e-12)
        np.testing.assert_allclose(y[order], c["flow"]["Fr"][ref], rtol=1e-12)
        np.testing.assert_allclose(e[order], c["flow"]["Fr_err_used"][ref], rtol=1e-12)
    if "incline_h_stop" in figs and "h_stop" in c:
        d = _series(figs["incline_h_stop"], "h_stop data")
        np.testing.assert_array_equal(d.y, c["h_stop"]["h_stop"])
        unit = r.options["units"]["length"]
        assert f"({unit})" in figs["incline_h_stop"].panels[0].ylabel


@pytest.mark.slow
def test_forterre_pouliquen_point_on_the_master_curve(results):
    """The published steady flow: Fr = 1.020 at h/h_stop = 7.50 (docs/physics.md §3), drawn there."""
    r = _fit("forterre_pouliquen_2003", results)
    fd = {f.stem: f for f in scene_figures(r)}["incline_collapse"]
    s = [s for s in fd.series if s.name.startswith("flow runs")][0]
    assert s.x[0] == pytest.approx(7.50, abs=0.01)
    assert s.y[0] == pytest.approx(1.020, abs=5e-4)
