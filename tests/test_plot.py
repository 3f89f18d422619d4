"""granjax.plot: figures hold the data they were given, use the passed axes, survive NaN."""


import matplotlib

matplotlib.use("Agg")  # noqa: E402  (tests never open windows)

import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

from granjax import incline
from granjax import plot as gp


def _lines_with(ax, label):
    """Lines labelled ``label``, including the data line of a labelled errorbar container."""
    found = [ln for ln in ax.get_lines() if ln.get_label() == label]
    found += [c.lines[0] for c in ax.containers if c.get_label() == label and c.lines[0] is not None]
    return found


def _xy(line):
    return np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float)


def test_no_pyplot_state():
    import matplotlib.pyplot as plt

    before = plt.get_fignums()
    gp.couette_velocity([0, 1, 2], [1.0, 0.5, 0.2])
    assert plt.get_fignums() == before


def test_couette_velocity_data_model_residuals_and_masking():
    n = np.arange(8.0)
    v = np.exp(-n)
    v[5], v[6] = -1e-4, 0.0  # creep below zero
    v[3] = np.nan
    err = 0.1 * np.abs(v) + 1e-4
    grid = np.linspace(0, 7, 29)
    fig = gp.couette_velocity(n, v, v_err=err, model={"fit": (grid, np.exp(-grid))})
    ax_v, ax_r = fig.axes
    assert ax_v.get_yscale() == "log"
    assert "velocity" in ax_v.get_ylabel() and "layer n" in ax_r.get_xlabel()
    # the positive finite data points, exactly (errorbar line carries the label)
    data = _lines_with(ax_v, "data")
    x, y = _xy(data[0])
    keep = np.isfinite(v) & (v > 0)
    np.testing.assert_array_equal(x, n[keep])
    np.testing.assert_array_equal(y, v[keep])
    # non-positive layers marked off-axis and counted in the legend
    labels = [t.get_text() for t in ax_v.get_legend().get_texts()]
    assert any("2 layers" in t and "off the log axis" in t for t in labels)
    off = [ln for ln in ax_v.get_lines() if "off the log axis" in ln.get_label()][0]
    np.testing.assert_array_equal(off.get_xdata(), [5.0, 6.0])
    # model curve
    mx, my = _xy(_lines_with(ax_v, "fit")[0])
    np.testing.assert_allclose(my, np.exp(-mx))
    # residuals: (v - model)/err at the finite points; on the grid the model is exact
    rx = np.concatenate([_xy(ln)[0] for ln in ax_r.get_lines() if len(ln.get_xdata()) > 2])
    ry = np.concatenate([_xy(ln)[1] for ln in ax_r.get_lines() if len(ln.get_xdata()) > 2])
    expect = (v - np.exp(-n)) / err
    for xi, yi in zip(rx, ry):
        np.testing.assert_allclose(yi, expect[int(xi)], rtol=1e-6, atol=1e-9)
    assert "σ" in ax_r.get_ylabel()


def test_couette_velocity_uses_passed_axes():
    fig = Figure()
    a, b = fig.subplots(2, 1)
    assert gp.couette_velocity([0, 1], [1, 0.1], model=([0, 1], [1, 0.1]), ax=(a, b)) is fig
    fig2 = Figure()
    ax = fig2.subplots()
    assert gp.couette_velocity([0, 1], [1, 0.1], ax=ax) is fig2
    assert len(fig2.axes) == 1


def test_couette_velocity_fitted_mask():
    n = np.arange(5.0)
    v = np.exp(-n)
    fig = gp.couette_velocity(n, v, fitted=n < 3, residuals=False)
    x, _ = _xy(_lines_with(fig.axes[0], "not fitted")[0])
    np.testing.assert_array_equal(x, [3.0, 4.0])


def test_couette_regime_verdict_and_lines():
    n = np.arange(10.0)
    lam, lam_star = 20.0, 0.5
    v = np.exp(-n / lam_star - n * (n + 1) / (2 * lam))
    fig = gp.couette_regime(n, v, lam=lam, lam_star=lam_star, log_v0=0.0)
    a1, a2 = fig.axes
    assert "exponential regime" in fig._suptitle.get_text()
    x1, y1 = _xy(_lines_with(a1, "data")[0])
    x2, _ = _xy(_lines_with(a2, "data")[0])
    np.testing.assert_allclose(y1, np.log(v))
    np.testing.assert_allclose(x2, n ** 2)
    # one-sided model passes through the data exactly
    mx, my = _xy(_lines_with(a1, "one-sided model")[0])
    np.testing.assert_allclose(np.interp(n, mx, my), np.log(v), atol=0.05)
    # Gaussian regime when lam_star ~ lam
    fig = gp.couette_regime(n, v, lam=2.0, lam_star=4.5)
    assert "Gaussian regime" in fig._suptitle.get_text()


def test_couette_density_labels_and_shared_lambda():
    n = np.arange(1.0, 10)
    rho = 0.6 * (1 - 0.2 * np.exp(-n / 2))
    rho[4] = np.nan
    fig = gp.couette_density(n, rho, rho_err=np.full(9, 0.01), model=(n, rho), rho_cp=0.6,
                             lam=2.0, lam_err=0.3)
    ax = fig.axes[0]
    texts = " ".join(t.get_text() for t in ax.get_legend().get_texts())
    assert "λ = 2.00 ± 0.30 layers (shared with v)" in texts
    x, y = _xy(_lines_with(ax, "data")[0])
    np.testing.assert_array_equal(x, n[np.isfinite(rho)])


PARAMS = {"mu_1": np.tan(np.radians(20.9)), "mu_2": np.tan(np.radians(32.76)), "L": 0.825}


def test_incline_collapse_colours_per_angle_and_coordinates():
    theta = np.radians([22.0, 22.0, 25.0, 25.0, 28.0])
    h = np.array([2.0, 3.0, 2.0, 4.0, 3.0])
    hs = np.asarray(incline.h_stop(theta, family="rational", **PARAMS))
    u = 0.136 * h / hs * np.sqrt(h)
    u[-1] = 0.0  # stopped run
    fig = gp.incline_collapse(theta, h, u, family="rational", params={**PARAMS, "beta": 0.136},
                              beta=0.136)
    ax = fig.axes[0]
    labs = [t.get_text() for t in ax.get_legend().get_texts()]
    assert {"θ = 22°", "θ = 25°", "θ = 28° (stopped)"} <= set(labs)
    colours = {lab: str(_lines_with(ax, lab)[0].get_color()) for lab in labs if lab.startswith("θ")}
    assert len(colours) == 3 and len(set(colours.values())) == 3
    x, y = _xy(_lines_with(ax, "θ = 25°")[0])
    np.testing.assert_allclose(x, h[2:4] / hs[2:4])
    np.testing.assert_allclose(y, 0.136 * h[2:4] / hs[2:4])
    assert "h_{\\rm stop}" in ax.get_xlabel() and "Froude" in ax.get_ylabel()


class _Fit:  # the minimal duck type of a FitResult
    def __init__(self, values, names, cov):
        self.values, self.param_names, self.covariance = values, names, np.asarray(cov)


def test_h_stop_band_matches_finite_differences():
    names = ("mu_1", "mu_2", "L")
    cov = np.diag([1e-6, 4e-6, 1e-3])
    cov[0, 2] = cov[2, 0] = 2e-5
    fit = _Fit(dict(PARAMS), names, cov)
    theta = np.radians([23.0, 26.0, 30.0])
    hs, sd = gp.h_stop_band(theta, fit, family="rational")
    eps = 1e-6
    jac = []
    for k in names:
        up = dict(PARAMS, **{k: PARAMS[k] + eps})
        dn = dict(PARAMS, **{k: PARAMS[k] - eps})
        jac.append((np.asarray(incline.h_stop(theta, family="rational", **up))
                    - np.asarray(incline.h_stop(theta, family="rational", **dn))) / (2 * eps))
    jac = np.array(jac).T
    np.testing.assert_allclose(sd, np.sqrt(np.einsum("ij,jk,ik->i", jac, cov, jac)), rtol=1e-5)
    np.testing.assert_allclose(hs, np.asarray(incline.h_stop(theta, family="rational", **PARAMS)))
    # fixed parameters (not in param_names) contribute nothing
    fit2 = _Fit(dict(PARAMS), ("L",), [[1e-3]])
    _, sd2 = gp.h_stop_band(theta, fit2, family="rational")
    np.testing.assert_allclose(sd2, np.abs(jac[:, 2]) * np.sqrt(1e-3), rtol=1e-5)


def test_incline_h_stop_figure_band_and_points():
    fit = _Fit(dict(PARAMS), ("mu_1", "mu_2", "L"), np.diag([1e-6, 4e-6, 1e-3]))
    fl = (np.radians([25.0, 28.0]), [3.0, 2.0])
    st = (np.radians([22.0]), [0.5])
    fig = gp.incline_h_stop(fit, family="rational", flowing=fl, stopped=st)
    ax = fig.axes[0]
    assert len(ax.collections) >= 1  # the band
    x, y = _xy(_lines_with(ax, "run stopped")[0])
    np.testing.assert_allclose(x, [22.0])
    assert "degrees" in ax.get_xlabel() and "(d)" in ax.get_ylabel()


def test_incline_profile_bagnold_fit_recovers_prefactor():
    h = 10.0
    z = np.linspace(0.25, 11.75, 24)
    v = 0.3 * (h ** 1.5 - np.clip(h - z, 0, None) ** 1.5)
    v[z > h] = 0.5  # dilute top, not fitted
    v[3] = np.nan
    fig = gp.incline_profile(z, v, h=h, label="run")
    ax = fig.axes[0]
    line = [ln for ln in ax.get_lines() if hasattr(ln, "bagnold_K")][0]
    assert line.bagnold_K == pytest.approx(0.3, rel=1e-12)
    x, y = _xy(_lines_with(ax, "run")[0])
    inside = np.isfinite(v) & (z <= h)
    np.testing.assert_array_equal(y, z[inside])
    assert "z" in ax.get_ylabel() and "velocity" in ax.get_xlabel()


def test_incline_hysteresis_two_branches():
    start = {"family": "rational", "mu_1": np.tan(np.radians(22.0)), "mu_2": PARAMS["mu_2"],
             "L": 1.2}
    fig = gp.incline_hysteresis(stop={"family": "rational", **PARAMS}, start=start,
                                theta_range=np.radians([21.0, 32.0]))
    ax = fig.axes[0]
    (s,) = [ln for ln in ax.get_lines() if "h_{\\rm stop}" in ln.get_label()]
    (b,) = [ln for ln in ax.get_lines() if "h_{\\rm start}" in ln.get_label()]
    assert np.all(_xy(b)[1] >= _xy(s)[1])


def test_correlation_matrix_values_and_nan():
    corr = np.array([[1.0, -0.8, np.nan], [-0.8, 1.0, np.nan], [np.nan, np.nan, np.nan]])
    fig = gp.correlation_matrix(corr, names=["a", "b", "c"])
    ax = fig.axes[0]
    texts = [t.get_text() for t in ax.texts]
    assert texts.count("-0.80") == 2 and "n/a" in texts
    assert [t.get_text() for t in ax.get_xticklabels()] == ["a", "b", "c"]
    np.testing.assert_array_equal(ax.images[0].get_array().mask, np.isnan(corr))


def test_correlation_matrix_from_fit_result():
    import jax.numpy as jnp

    from granjax.fit import Param, least_squares

    x = np.linspace(0, 1, 20)
    y = 2.0 + 3.0 * x

    def res(p, x, y):
        return (y - p["a"] - p["b"] * x) / 0.1

    r = least_squares(res, {"a": Param(1.0), "b": Param(1.0)}, args=(jnp.asarray(x), jnp.asarray(y)))
    fig = gp.correlation_matrix(r)
    c = np.asarray(r.correlation)
    assert f"{c[0, 1]:+.2f}" in [t.get_text() for t in fig.axes[0].texts]


def test_profile_likelihood_delta_chi2():
    g = np.linspace(-2, 2, 9)
    fig = gp.profile_likelihood({"p": (g, 10 + g ** 2)}, best={"p": 0.0, "chi2": 10.0},
                                stderr={"p": 1.0})
    ax = fig.axes[0]
    x, y = _xy(_lines_with(ax, "profile")[0])
    np.testing.assert_allclose(y, g ** 2)
    assert ax.get_ylabel() == "Δχ²"


def test_speed_vs_error_zero_error_and_log_axes():
    df = pd.DataFrame({"name": ["a", "b"], "time_s": [1e-3, 1e-2], "error": [1e-8, 0.0],
                       "kind": ["fidelity", "optimizer"]})
    fig = gp.speed_vs_error(df, group="kind")
    ax = fig.axes[0]
    assert ax.get_xscale() == ax.get_yscale() == "log"
    assert any("(error 0)" in ln.get_label() for ln in ax.get_lines())


def test_render_draws_exactly_the_figure_data(tmp_path):
    """The generic renderer draws the series it is given (points, band) and the CSV holds them."""
    from granjax.plot import FigureData, Panel, render

    x = np.arange(5.0)
    fd = FigureData("demo", "a title", [Panel("p", "x (u)", "y (v)", yscale="log")])
    fd.add("p", "data", x, np.exp(-x), 0.1 * np.exp(-x))
    fd.add("p", "model", x, np.exp(-x), 0.05 * np.exp(-x), "band")
    fig = render(fd)
    ax = fig.axes[0]
    assert ax.get_yscale() == "log" and ax.get_xlabel() == "x (u)"
    line = [c for c in ax.containers if c.get_label() == "data"][0].lines[0]
    np.testing.assert_array_equal(line.get_ydata(), np.exp(-x))
    fd.to_csv(tmp_path / "demo.csv")
    df = pd.read_csv(tmp_path / "demo.csv")
    assert list(df.columns) == ["panel", "series", "x", "y", "y_err"]
    assert len(df) == 10 and set(df["series"]) == {"data", "model"}
    np.testing.assert_allclose(df[df.series == "model"]["y_err"], 0.05 * np.exp(-x))


def test_write_scene_plots_every_png_has_its_csv(tmp_path):
    from granjax.scene import fit_scene

    n = np.arange(12)
    v = np.exp(-n / 1.2 - n * (n + 1) / 12.0)
    df = pd.DataFrame({"n": n, "v": v * (1 + 0.02 * np.cos(n)), "v_err": 0.02 * v + 1e-6})
    res = fit_scene({"scene": "couette", "fidelity": "one_sided", "units": {"velocity": "mm/s"},
                     "data": {"velocity": {}}}, data={"velocity": df})
    paths = gp.write_scene_plots(res, tmp_path)
    assert {p.stem for p in paths} == {"couette_velocity", "couette_regime", "correlation"}
    for p in paths:
        assert p.stat().st_size > 1000 and p.with_suffix(".csv").exists()
    fig = pd.read_csv(tmp_path / "couette_velocity.csv")
    assert set(fig["panel"]) == {"velocity", "residual"}
    from granjax.plot._scene import scene_figures

    vel = {f.stem: f for f in scene_figures(res)}["couette_velocity"]
    assert "mm/s" in vel.panels[0].ylabel  # the scene's unit, not "data units"


def test_every_character_of_the_labels_has_a_glyph(tmp_path):
    """Every non-ASCII character in granjax's sources (axis labels such as λ_ρ, √(g h), θ, −)
    is in matplotlib's default font: drawing them warns of no missing glyph (a batch run would
    print one warning per figure and character on stderr)."""
    import pathlib
    import warnings

    from matplotlib.figure import Figure

    root = pathlib.Path(gp.__file__).resolve().parents[1]
    chars = sorted({c for p in root.rglob("*.py") for c in p.read_text(encoding="utf-8") if ord(c) > 127})
    assert {"λ", "ρ", "θ", "√", "−"} <= set(chars)  # the labels' own characters are found
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fig = Figure()
        ax = fig.subplots()
        ax.set_title("".join(chars))
        ax.set_xlabel("".join(chars))
        fig.savefig(tmp_path / "glyphs.png")
    assert not [str(w.message) for w in caught]


def test_collapse_gives_every_angle_its_own_colour():
    """The scene's master-curve figure with 12 angles: 12 distinct colours (the default cycle
    of 10 would repeat), none of them the profiles' or the stopped runs'."""
    import math

    from granjax.plot._scene import scene_figures
    from granjax.scene import fit_scene

    rng = np.random.default_rng(3)
    mu1, mu2, L, beta = math.tan(math.radians(20)), math.tan(math.radians(34)), 4.0, 0.136
    theta = np.repeat(np.arange(21.0, 33.0), 3)
    t = np.tan(np.radians(theta))
    hs = L * (mu2 - t) / (t - mu1)
    h = hs * rng.uniform(2.0, 6.0, theta.size)
    u = beta * h / hs * np.sqrt(h) * (1 + 0.02 * rng.normal(size=theta.size))
    ts = np.tan(np.radians(np.arange(21.0, 33.0)))
    res = fit_scene({"scene": "incline", "units": {"length": "d", "velocity": "sqrt(g d)"},
                     "data": {"flow": {}, "h_stop": {}}},
                    data={"flow": pd.DataFrame({"theta_deg": theta, "h": h, "u": u}),
                          "h_stop": pd.DataFrame({"theta_deg": np.arange(21.0, 33.0), "h_stop": L * (mu2 - ts) / (ts - mu1)})},
                    progress=False)
    fd = {f.stem: f for f in scene_figures(res)}["incline_collapse"]
    runs = [s for s in fd.series if s.name.startswith("flow runs")]
    assert len(runs) == 12 and len({s.color for s in runs}) == 12


def test_render_titles_panels_and_draws_no_empty_axes():
    """Five panels on a 2 x 3 grid: five axes, each with its panel's title (couette_profiles
    gives each its run's id), no sixth empty one."""
    from granjax.plot import FigureData, Panel, render

    fd = FigureData("demo", "", [Panel(f"p{i}", "x", "y", title=f"R0{i}") for i in range(1, 6)], grid=(2, 3))
    for i in range(1, 6):
        fd.add(f"p{i}", "data", [0.0, 1.0], [1.0, 2.0])
    fig = render(fd)
    assert [a.get_title() for a in fig.axes] == ["R01", "R02", "R03", "R04", "R05"]


def test_posterior_corner_plot_in_the_scenes_units():
    """The corner plot of a Couette fit in mm: lam and lam_star drawn in mm (the draws of
    posterior.csv, in layers, times the bead diameter; the diagonal's top axis in layers),
    log_v0 labelled as the ln of a velocity in mm/s; in a scene in layers, lam in layers."""
    from granjax.plot._scene import _render_corner, scene_figures
    from granjax.scene import fit_scene
    from granjax.scene._result import Frame

    bead = 2.0
    n = np.arange(14)
    v = 40 * np.exp(-n / 1.2 - n * (n + 1) / 12.0)
    df = pd.DataFrame({"y": bead * n, "v": v * (1 + 0.02 * np.cos(n)), "v_err": 0.02 * v + 1e-6})
    scene = {"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}},
             "units": {"length": "mm", "velocity": "mm/s", "bead_diameter": bead}}
    for units, lam_label in ((scene["units"], "lam (mm)"), ({"velocity": "mm/s"}, "lam (layers)")):
        res = fit_scene({**scene, "units": units}, data={"velocity": df if units.get("length") else df.assign(y=n)},
                        progress=False)
        names = list(res.parameters)
        draws = {k: res.parameters[k].value * (1 + 0.01 * np.linspace(-1, 1, 50)) for k in names}
        res.curves["posterior"] = Frame({"panel": np.repeat(np.asarray(names, dtype=object), 50),
                                         "series": np.full(50 * len(names), "chain 0", dtype=object),
                                         "x": np.tile(np.arange(50.0), len(names)),
                                         "y": np.concatenate([draws[k] for k in names]),
                                         "y_err": np.full(50 * len(names), np.nan)})
        fd = {f.stem: f for f in scene_figures(res)}["posterior"]
        assert fd.labels["lam"] == lam_label and fd.labels["log_v0"] == "log_v0 (ln of v0 in mm/s)"
        fig = _render_corner(fd)
        k = len(names)
        bottom = [fig.axes[(k - 1) * k + j] for j in range(k)]
        assert [a.get_xlabel() for a in bottom] == [fd.labels[m] for m in names]
        i = names.index("lam")
        diag = fig.axes[i * k + i]
        counts_x = diag.patches[0].get_x(), diag.patches[-1].get_x() + diag.patches[-1].get_width()
        factor = bead if units.get("length") else 1.0
        np.testing.assert_allclose(counts_x, [draws["lam"].min() * factor, draws["lam"].max() * factor], rtol=1e-12)
        assert [c.get_xlabel() for c in diag.child_axes] == (["layers"] if units.get("length") else [])


def test_batch_summary_against_a_per_run_column_of_dates():
    """[plot] x naming a per-run column of labels (a date): the profiles in the labels' text
    order (ISO dates in time order), each label at its tick, the numbers unchanged."""
    import matplotlib.pyplot as plt

    from granjax.plot._scene import _summary, render
    from granjax.scene import Frame, SceneResult, Settings

    prof = Frame({"profile_id": np.asarray(["a", "b", "c"], dtype=object),
                  "date": np.asarray(["2024-05-03", "2024-05-01", "2024-05-02"], dtype=object),
                  "lam_star": np.asarray([3.0, 1.0, 2.0]), "lam_star_err": np.asarray([0.1, 0.1, 0.1])})
    res = SceneResult(scene="couette", scene_file=None, title="dates", operation="fit", model="m", parameters={},
                      derived={}, observables={}, correlation=None, statistics=None,
                      options=Settings(units={"length": "d"}, plot_x="date"), tables={}, notes=[], profiles=prof)
    fd = _summary(res)
    (series,) = [s for s in fd.series if s.panel == "lam_star"]
    np.testing.assert_array_equal(series.x, [2.0, 0.0, 1.0])  # 05-03 is the last of the three
    np.testing.assert_array_equal(series.y, [3.0, 1.0, 2.0])
    fig = render(fd)
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["2024-05-01", "2024-05-02", "2024-05-03"]
    assert ax.get_xlabel() == "date (in its text order)"
    plt.close(fig)
