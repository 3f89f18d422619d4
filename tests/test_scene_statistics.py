"""Statistics of a scene result (issue 37): goodness of fit and its note, ``scale_errors``,
Student-t intervals where a scale is estimated, depth observables at the model's exact crossing,
the shared-lambda test's path where error scales are estimated. References: scipy.stats' laws,
scipy.optimize.brentq on the paper's closed form (velsol)."""

from __future__ import annotations

import json
import math
import numpy as np
import pandas as pd
import pytest
from scipy import optimize, stats

import granjax
from granjax import couette

N = np.arange(20)
LAM, LAM_STAR = 4.0, 1.2
VELOCITY = {"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}}}


def _velocity_table(err_factor=None, seed=5):
    v = np.exp(np.asarray(couette.profile(N, lam=LAM, lam_star=LAM_STAR, fidelity="one_sided").log_v))
    sigma = 0.05 * v + 1e-4
    table = pd.DataFrame({"n": N, "v": v + sigma * np.random.default_rng(seed).normal(size=N.size)})
    if err_factor is not None:
        table["v_err"] = err_factor * sigma
    return table


def _fit(table, **kw):
    return granjax.fit_scene(VELOCITY, data={"velocity": table}, progress=False, **kw)


@pytest.fixture(scope="module")
def understated():
    return _fit(_velocity_table(0.5))


def test_understated_errors_get_a_goodness_of_fit_note(understated):
    st = understated.statistics
    assert st.absolute_sigma and st.redchi > 2.5
    assert st.gof_p_value == pytest.approx(stats.chi2.sf(st.chi2, st.dof), rel=1e-9)
    assert st.gof_p_value < 1e-3 and st.gof.startswith("implausibly large")
    notes = [n for n in understated.notes if n.startswith("goodness of fit")]
    assert len(notes) == 1 and "understated" in notes[0] and "--scale-errors" in notes[0]
    # given errors: normal quantiles
    p = understated.parameters["lam_star"]
    z = stats.norm.ppf(0.975)
    assert p.ci95 == pytest.approx((p.value - z * p.stderr, p.value + z * p.stderr))
    assert "normal quantiles" in st.intervals


def test_right_errors_get_no_note():
    res = _fit(_velocity_table(1.0))
    assert res.statistics.gof.startswith("plausible")
    assert not [n for n in res.notes if n.startswith("goodness of fit")]


def test_scale_errors_rescales_and_says_so(understated):
    res = _fit(_velocity_table(0.5), scale_errors=True)
    st = res.statistics
    assert not st.absolute_sigma and st.gof_p_value is None and "scale_errors = true" in st.gof
    assert "scale_errors = true" in res.tables["velocity"]["errors"]["rule"]
    assert not [n for n in res.notes if n.startswith("goodness of fit")]
    # the same optimum (the weights are the same up to a common factor); error bars rescaled
    # by sqrt(chi2/dof) of the given-errors fit
    a, b = understated.parameters["lam_star"], res.parameters["lam_star"]
    assert b.value == pytest.approx(a.value, rel=1e-6)
    assert b.stderr == pytest.approx(a.stderr * math.sqrt(understated.statistics.redchi), rel=1e-4)
    # intervals with Student's t on the fit's dof
    t = stats.t.ppf(0.975, st.dof)
    assert b.ci95 == pytest.approx((b.value - t * b.stderr, b.value + t * b.stderr))
    t68 = stats.t.ppf(stats.norm.cdf(1.0), st.dof)
    assert b.ci68 == pytest.approx((b.value - t68 * b.stderr, b.value + t68 * b.stderr))
    with pytest.raises(granjax.ParameterError, match="scale_errors"):
        _fit(_velocity_table(0.5), scale_errors="yes")


def test_cli_scale_errors_flag(tmp_path, capsys):
    from granjax.cli import main

    table = _velocity_table(0.5)
    table.to_csv(tmp_path / "v.csv", index=False)
    (tmp_path / "scene.toml").write_text('scene = "couette"\nfidelity = "one_sided"\n[data.velocity]\npath = "v.csv"\n')
    out = tmp_path / "out"
    code = main(["fit", str(tmp_path / "scene.toml"), "--out", str(out), "--no-plots", "--scale-errors"])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    res = json.loads((out / "result.json").read_text())
    assert res["statistics"]["absolute_sigma"] is False and "scale_errors" in res["statistics"]["gof"]
    assert "Student-t" in res["statistics"]["intervals"]
    assert len(res["parameters"]["lam_star"]["ci95"]) == 2
    assert "goodness of fit: not tested" in printed.out and "95%: [" in printed.out


def test_depths_are_the_exact_crossings_of_the_closed_form():
    """One-sided model without a wall: ln v = ln v0 - n/lam_* - n(n+1)/(2 lam) at any n; the
    depths are its exact roots (brentq), not a whole-layer interpolation."""
    res = _fit(_velocity_table())
    lam, lam_star = res.parameters["lam"].value, res.parameters["lam_star"].value

    def fall(n):
        return n / lam_star + n * (n + 1) / (2 * lam)

    for name, drop in (("depth_half", math.log(2)), ("depth_e", 1.0), ("depth_percent", math.log(100))):
        exact = optimize.brentq(lambda n: fall(n) - drop, 0.0, 1e3, xtol=1e-14)
        assert res.observables[name].value == pytest.approx(exact, rel=1e-12)
        assert res.observables[name].stderr > 0


@pytest.mark.slow
def test_depths_of_a_grid_fidelity_are_crossings_of_the_model_it_fits():
    """Symmetric model: between layers the fit evaluates ln v interpolated linearly; the depth
    is that function's crossing (checked on the model's own profile)."""
    res = _fit(_velocity_table(), fidelity="symmetric")
    lam, lam_star = res.parameters["lam"].value, res.parameters["lam_star"].value
    log_v = np.asarray(couette.profile(np.arange(40), lam=lam, lam_star=lam_star, fidelity="symmetric",
                                       log_v0=res.parameters["log_v0"].value).log_v)
    target = res.parameters["log_v0"].value - 1.0
    j = int(np.argmax(log_v <= target))
    exact = optimize.brentq(lambda n: np.interp(n, np.arange(40), log_v) - target, j - 1, j, xtol=1e-14)
    assert res.observables["depth_e"].value == pytest.approx(exact, rel=1e-9)


def _joint(seed, errors):
    rng = np.random.default_rng(seed)
    v = np.exp(np.asarray(couette.profile(N, lam=LAM, lam_star=LAM_STAR, fidelity="one_sided").log_v))
    ve = 0.05 * v + 1e-4
    rho = 0.6 * (1 - 0.3 * np.exp(-N / LAM))
    vel = pd.DataFrame({"n": N, "v": v + ve * rng.normal(size=N.size)})
    den = pd.DataFrame({"n": N, "rho": rho + 0.004 * rng.normal(size=N.size)})
    if errors:
        vel["v_err"], den["rho_err"] = ve, 0.004
    return {"velocity": vel, "density": den}


@pytest.mark.slow
def test_shared_lambda_with_estimated_scales_uses_a_calibrated_path():
    """No error columns: the chi-square(1) law does not hold (docs/validation.md §1); with the
    bootstrap switched off the F-type test is the p-value, and it is scipy's F(1, dof) tail."""
    scene = {"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}, "density": {}},
             "options": {"shared_lambda_bootstrap": 0}}
    test = granjax.fit_scene(scene, data=_joint(3, errors=False), progress=False).tests["shared_lambda"]
    assert test["scales_estimated"] == ["density", "velocity"] and test["parameters_at_bounds"] == []
    assert test["method"] == "f" and test["p_value"] == test["p_value_f"]
    n = 2 * N.size
    assert test["dof_f"] == n - 6 - 1  # lam_v, lam_rho, lam_star, log_v0, a, rho_cp free; 2 scales
    f = math.expm1(test["statistic"] / n) * test["dof_f"]
    assert test["p_value_f"] == pytest.approx(stats.f.sf(f, 1, test["dof_f"]), rel=1e-9)
    assert "F-type test" in test["verdict"]
    # given errors: chi-square, as before
    scene["options"] = {"shared_lambda_bootstrap": 0}
    given = granjax.fit_scene(scene, data=_joint(3, errors=True), progress=False).tests["shared_lambda"]
    assert given["method"] == "chi2" and given["scales_estimated"] == []


def _chute(surface: bool, seed=11):
    """Flow runs and h_stop of a rational law (mu_1 = tan 21, mu_2 = tan 33, L = 4 d) obeying
    Pouliquen's rule Fr = beta h / h_stop with beta = 0.136 for the depth-averaged u; the flow
    table holds the surface velocity 5/3 u where ``surface`` (Bagnold profile, no slip)."""
    rng = np.random.default_rng(seed)
    mu1, mu2, L, beta = math.tan(math.radians(21)), math.tan(math.radians(33)), 4.0, 0.136
    theta = np.repeat(np.arange(23.0, 31.0), 4)
    t = np.tan(np.radians(theta))
    hs = L * (mu2 - t) / (t - mu1)
    h = hs * rng.uniform(2.0, 6.0, theta.size)
    u = beta * h / hs * np.sqrt(h)
    if surface:
        u = u * 5.0 / 3.0
    u = u * (1 + 0.03 * rng.normal(size=u.size))
    th_s = np.arange(22.0, 32.0)
    ts = np.tan(np.radians(th_s))
    h_stop = L * (mu2 - ts) / (ts - mu1) * (1 + 0.03 * rng.normal(size=ts.size))
    return {"flow": pd.DataFrame({"theta_deg": theta, "h": h, "u": u}),
            "h_stop": pd.DataFrame({"theta_deg": th_s, "h_stop": h_stop})}, beta


def test_surface_velocities_give_the_depth_averaged_flow_rule():
    data, beta = _chute(surface=True)
    scene = {"scene": "incline", "units": {"length": "d", "velocity": "sqrt(g d)"},
             "data": {"flow": {"velocity": "surface"}, "h_stop": {}}}
    res = granjax.fit_scene(scene, data=data, progress=False)
    b = res.parameters["beta"]
    assert abs(b.value - beta) < 3 * b.stderr, (b.value, b.stderr)
    assert res.options["flow_velocity"].startswith("surface")
    flow = res.curves["flow"]
    np.testing.assert_allclose(flow["u_mean"], 0.6 * flow["u"])
    # read as depth averages, the same table gives a beta 5/3 too high
    scene["data"]["flow"] = {}
    wrong = granjax.fit_scene(scene, data=data, progress=False).parameters["beta"]
    assert wrong.value == pytest.approx(b.value * 5 / 3, rel=1e-3)
    # the key belongs to flow tables only
    scene["data"] = {"flow": {}, "h_stop": {"velocity": "surface"}}
    with pytest.raises(granjax.DataError, match="velocity"):
        granjax.fit_scene(scene, data=data, progress=False)


@pytest.mark.slow
def test_surface_velocities_with_a_basal_slip():
    """``[data.flow] slip = s``: surface velocities of runs that slip by s u_surface at the base
    average to (3/5 + 2/5 s) u_surface (docs/physics.md §2), which recovers beta; a scene whose
    profiles fit a base slip reports their slip fraction v_slip / v(h) and notes a flow table
    converted with another one."""
    s = 0.3
    data, beta = _chute(surface=True)
    data["flow"]["u"] *= 0.6 / (0.6 + 0.4 * s)  # the same runs' surface velocity, slipping by s
    scene = {"scene": "incline", "units": {"length": "d", "velocity": "sqrt(g d)"},
             "data": {"flow": {"velocity": "surface", "slip": s}, "h_stop": {}}}
    res = granjax.fit_scene(scene, data=data, progress=False)
    b = res.parameters["beta"]
    assert abs(b.value - beta) < 3 * b.stderr, (b.value, b.stderr)
    np.testing.assert_allclose(res.curves["flow"]["u_mean"], (0.6 + 0.4 * s) * res.curves["flow"]["u"])
    assert "slip of 0.3" in res.options["flow_velocity"]
    scene["data"]["flow"] = {"slip": s}  # slip without surface velocities means nothing
    with pytest.raises(granjax.DataError, match="slip"):
        granjax.fit_scene(scene, data=data, progress=False)

    # two profiles v = v_b + A (h^1.5 - (h - z)^1.5), slipping by v_b / v(h) = 0.25 and 0.40
    rows = []
    for pid, th, h, frac in (("p1", 24.0, 20.0, 0.25), ("p2", 27.0, 25.0, 0.40)):
        z = np.linspace(0.0, h, 15)
        amp = 0.01
        vb = frac / (1 - frac) * amp * h ** 1.5
        rows += [(pid, th, h, zz, vb + amp * (h ** 1.5 - (h - zz) ** 1.5)) for zz in z]
    prof = pd.DataFrame(rows, columns=["profile_id", "theta_deg", "h", "z", "v"])
    prof["v_err"] = 1e-3 * prof["v"].max()
    res = granjax.fit_scene({"scene": "incline", "units": {"length": "d", "velocity": "sqrt(g d)"},
                             "options": {"base_slip": True}, "data": {"profile": {}}},
                            data={"profile": prof}, progress=False)
    assert res.options["profile_slip_fraction"] == pytest.approx((0.25 + 0.40) / 2, rel=1e-6)
    # surface velocities without a slip of their own, in a scene whose profiles fit one: the flow
    # table is converted with the profiles' fitted slip (issue 40), which recovers beta from runs
    # that slip like the profiles (0.325); the fit without that conversion is biased
    s = (0.25 + 0.40) / 2
    data, _ = _chute(surface=True)
    data["flow"]["u"] *= 0.6 / (0.6 + 0.4 * s)
    scene = {"scene": "incline", "units": {"length": "d", "velocity": "sqrt(g d)"}, "options": {"base_slip": True},
             "data": {"flow": {"velocity": "surface"}, "h_stop": {}, "profile": {}}}
    res = granjax.fit_scene(scene, data={**data, "profile": prof}, progress=False)
    assert res.statistics.converged
    assert res.options["profile_slip_fraction"] == pytest.approx(s, rel=1e-6)
    assert "slip of 0.325 u (the profiles' fitted slip fraction)" in res.options["flow_velocity"]
    np.testing.assert_allclose(res.curves["flow"]["u_mean"], (0.6 + 0.4 * s) * res.curves["flow"]["u"], rtol=1e-6)
    b = res.parameters["beta"]
    assert abs(b.value - beta) < 3 * b.stderr, (b.value, b.stderr)
    assert not any("slip" in n for n in res.notes), res.notes
    # a slip the user gives is used as given; one far from the profiles' gets a note
    scene["data"]["flow"] = {"velocity": "surface", "slip": 0.0}
    res = granjax.fit_scene(scene, data={**data, "profile": prof}, progress=False)
    assert "without slip" in res.options["flow_velocity"]
    assert abs(res.parameters["beta"].value - beta) > 3 * res.parameters["beta"].stderr
    assert any("give slip = 0.325" in n for n in res.notes), res.notes
