"""Scenes from Python: loading, schemas, the typed result, honest status, row order, fidelity by
evidence and the observables that do not depend on it."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from granjax import DataError, couette
from granjax.scene import SCHEMA_NAMES, Estimate, Quantity, Statistics, compare_scene, fit_scene, schema

HERE = Path(__file__).parent
GOOD = HERE / "data" / "good"
ROOT = HERE.parent


def test_schemas_are_valid_and_one_copy():
    import jsonschema

    for name in SCHEMA_NAMES:
        s = schema(name)
        jsonschema.Draft202012Validator.check_schema(s)
        assert s["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    # one copy: data_schemas/ is the package folder, and the scene schema defines its table once
    assert (ROOT / "data_schemas").resolve() == (ROOT / "granjax" / "schemas").resolve()
    scene = schema("scene")
    assert "table" in scene["$defs"]
    assert all(v == {"$ref": "#/$defs/table"} for v in scene["properties"]["data"]["properties"].values())


def _velocity_df():
    return pd.read_csv(GOOD / "velocity.csv")


def _synthetic(lam=3.0, lam_star=1.5, n=12, rel=0.02, seed=1, fidelity="one_sided", density=False):
    nn = np.arange(n)
    v = np.exp(np.asarray(couette.profile(nn, lam=lam, lam_star=lam_star, fidelity=fidelity).log_v))
    err = rel * v + 1e-6
    rng = np.random.default_rng(seed)
    df = pd.DataFrame({"n": nn, "v": v + rng.normal(0, 1, n) * err, "v_err": err})
    if not density:
        return df
    rho = 0.62 * (1 - 0.3 * np.exp(-nn[1:] / lam))
    rerr = np.full(n - 1, 0.004)
    return df, pd.DataFrame({"n": nn[1:], "rho": rho + rng.normal(0, 1, n - 1) * rerr, "rho_err": rerr})


@pytest.fixture(scope="module")
def velocity_result():
    scene = {"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}}}
    return fit_scene(scene, data={"velocity": _velocity_df()})


def test_result_is_typed(velocity_result):
    r = velocity_result
    assert all(isinstance(p, Estimate) for p in r.parameters.values())
    assert all(isinstance(q, Quantity) for q in r.observables.values())
    assert isinstance(r.statistics, Statistics)
    # settings and tables are typed too (frozen, read like their JSON): no dict to mutate
    from granjax.scene import ErrorRule, Settings, TableSummary
    from granjax.scene.kinds.couette import CouetteSettings

    assert isinstance(r.options, CouetteSettings) and isinstance(r.options, Settings)
    assert r.options.fidelity == "one_sided" and r.options["lam_link"] == r.options.lam_link == "shared"
    assert "plot_x" not in r.options and "fidelity_counts" not in r.options
    t = r.tables["velocity"]
    assert isinstance(t, TableSummary) and isinstance(t.errors, ErrorRule) and t.errors.absolute_sigma is False
    assert t.errors.scale == pytest.approx(math.sqrt(r.statistics.chi2_raw / r.statistics.chi2), rel=1e-9)
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.options.fidelity = "coupled"
    d = r.to_dict()
    assert d["options"] == r.options.to_dict() and d["tables"]["velocity"]["errors"]["rule"] == t.errors.rule
    r.validate()
    assert d["format"] == "granjax-result/2"
    assert d["statistics"]["status"] in ("converged", "at_bound")


def test_negative_deep_layers_are_data(velocity_result):
    df = _velocity_df()
    assert (df["v"] < 0).any()  # the table has creeping layers below zero
    r = velocity_result
    assert r.statistics.converged
    curve = r.curves["velocity"]
    assert len(curve) == len(df) and np.all(np.isfinite(curve["residual"]))
    assert "floor" in r.tables["velocity"]["errors"]["rule"]
    # the estimated scale makes chi2/dof = 1 (no error column)
    assert r.statistics.redchi == pytest.approx(1.0, rel=1e-9)
    assert r.statistics.absolute_sigma is False


def test_path_and_dict_give_same_numbers(velocity_result, tmp_path):
    (tmp_path / "v.csv").write_text((GOOD / "velocity.csv").read_text())
    (tmp_path / "s.toml").write_text('scene = "couette"\nfidelity = "one_sided"\n[data.velocity]\npath = "v.csv"\n')
    r = fit_scene(tmp_path / "s.toml")
    assert r.values == velocity_result.values


def test_only_constrained_parameters_exist(velocity_result):
    assert set(velocity_result.parameters) == {"log_v0", "lam", "lam_star"}
    with pytest.raises(DataError, match="no table") as e:
        fit_scene({"scene": "couette", "data": {"velocity": {}}, "parameters": {"a": 0.3}},
                  data={"velocity": _velocity_df()})
    assert "'a'" in str(e.value)
    with pytest.raises(DataError, match="did you mean 'lam_star'"):
        fit_scene({"scene": "couette", "data": {"velocity": {}}, "parameters": {"lam_stra": 0.3}},
                  data={"velocity": _velocity_df()})


def test_density_only_and_alias():
    d = pd.read_csv(GOOD / "density.csv")
    sc = {"scene": "couette", "data": {"density": {"columns": {"rho": "solid_fraction"}}}}
    r = fit_scene(sc, data={"density": d})
    assert set(r.parameters) == {"rho_cp", "a", "lam"}
    assert 0.5 < r.values["rho_cp"] < 0.7
    assert set(r.observables) == {"lam"}


def test_synthetic_recovery_with_errors():
    df = _synthetic()
    r = fit_scene({"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}}}, data={"velocity": df})
    assert abs(r.values["lam"] - 3.0) < 4 * r.stderr["lam"]
    assert abs(r.values["lam_star"] - 1.5) < 4 * r.stderr["lam_star"]
    assert r.statistics.absolute_sigma is True
    assert r.status == "converged"


@pytest.mark.parametrize("order", ["shuffled", "reversed"])
@pytest.mark.slow
def test_row_order_never_changes_the_answer(order):
    """Issue: the data were sorted by n but the error column stayed in file order."""
    df, dens = _synthetic(lam=4.0, lam_star=1.0, n=18, density=True)
    df = df.assign(v_err=df["v_err"] * np.linspace(0.5, 3.0, len(df)))  # unequal error bars
    scene = {"scene": "couette", "fidelity": "symmetric", "data": {"velocity": {}, "density": {}}}
    base = fit_scene(scene, data={"velocity": df, "density": dens})
    perm = np.random.default_rng(7).permutation(len(df)) if order == "shuffled" else np.arange(len(df))[::-1]
    permd = np.random.default_rng(8).permutation(len(dens)) if order == "shuffled" else np.arange(len(dens))[::-1]
    other = fit_scene(scene, data={"velocity": df.iloc[perm], "density": dens.iloc[permd]})
    assert other.values == base.values  # bit for bit
    assert other.stderr == base.stderr
    assert other.statistics == base.statistics
    # and without an error column (the automatic noise floor is computed on the canonical rows)
    nov = df.drop(columns="v_err")
    a = fit_scene({"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}}}, data={"velocity": nov})
    b = fit_scene({"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}}},
                  data={"velocity": nov.iloc[perm]})
    assert a.values == b.values and a.tables["velocity"]["errors"] == b.tables["velocity"]["errors"]


@pytest.mark.slow
def test_auto_chooses_by_evidence_at_each_optimum():
    """Strong coupling (lam_star ~ lam): the symmetric recursion is what the data were drawn from;
    "auto" must fit every fidelity at its own optimum and keep the cheaper one only within
    the AIC threshold."""
    df = _synthetic(lam=2.0, lam_star=2.5, n=14, rel=0.01, seed=3, fidelity="symmetric")
    r = fit_scene({"scene": "couette", "fidelity": "auto", "data": {"velocity": {}}}, data={"velocity": df})
    fids = {f["fidelity"]: f for f in r.fidelities}
    assert set(fids) == {"one_sided", "symmetric", "coupled"}
    ok = {k: f for k, f in fids.items() if f["status"] in ("converged", "at_bound")}
    best = min(ok, key=lambda k: ok[k]["aic"])
    chosen = r.options["fidelity"]
    order = ("one_sided", "symmetric", "coupled")
    assert ok[chosen]["aic"] - ok[best]["aic"] < 2.0
    assert all(ok[k]["aic"] - ok[best]["aic"] >= 2.0 for k in ok if order.index(k) < order.index(chosen))
    # each fidelity at its own optimum: its chi2 is what a fit at that fidelity alone gives
    alone = fit_scene({"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}}}, data={"velocity": df})
    assert fids["one_sided"]["chi2"] == pytest.approx(alone.statistics.chi2, rel=1e-9)
    assert chosen == "symmetric" or fids["symmetric"]["aic"] - fids[chosen]["aic"] > -2.0


@pytest.mark.slow
def test_observables_agree_between_fidelities():
    """Weak coupling: one_sided and symmetric both describe the data; the depths they report agree
    within their errors (lam_star means something different at each fidelity, the depths do not)."""
    df = _synthetic(lam=6.0, lam_star=0.5, n=10, rel=0.03, seed=5, fidelity="symmetric")
    res = {f: fit_scene({"scene": "couette", "fidelity": f, "data": {"velocity": {}}}, data={"velocity": df})
           for f in ("one_sided", "symmetric")}
    for name in ("depth_half", "depth_e", "depth_percent"):
        a, b = (res[f].observables[name] for f in ("one_sided", "symmetric"))
        assert a.stderr is not None and b.stderr is not None
        assert abs(a.value - b.value) < 2 * math.hypot(a.stderr, b.stderr), name


def test_observable_values_against_closed_form():
    """one_sided: ln v = ln v0 - n/lam_star - n(n+1)/(2 lam) is a quadratic in n; the depth where
    v = v0/2 solves n^2/(2 lam) + n (1/lam_star + 1/(2 lam)) = ln 2: the depths are that
    quadratic's positive root, the exact crossing of the continuous model (issue 37; a linear
    interpolation of ln v between whole layers read them up to 5 % low)."""
    df = _synthetic(lam=3.0, lam_star=1.5, n=12, rel=0.02)
    r = fit_scene({"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}}}, data={"velocity": df})
    lam, ls = r.values["lam"], r.values["lam_star"]
    for name, drop in (("depth_half", math.log(2)), ("depth_e", 1.0), ("depth_percent", math.log(100))):
        b = 1 / ls + 1 / (2 * lam)
        expect = lam * (-b + math.sqrt(b * b + 2 * drop / lam))  # the quadratic formula
        assert r.observables[name].value == pytest.approx(expect, rel=1e-9)
        layers = next(k for k in range(1, 40) if k / ls + k * (k + 1) / (2 * lam) >= drop)
        assert layers - 1 <= expect <= layers


def test_crossing_depth_against_a_loop():
    """The depth where ln v falls to a level: linear interpolation of ln v between the layers,
    NaN for a level never reached or already passed at the first layer, checked against a plain
    loop (levels on a plateau and between layers included)."""
    from granjax.scene.kinds.couette._model import _crossing

    layers = np.arange(12.0)
    log_v = -0.3 * layers - 0.02 * layers**2
    log_v[7:9] = log_v[6]  # a plateau
    levels = np.array([-0.1, -1.0, -1.5, -2.9, 0.5, -50.0])

    import jax.numpy as jnp

    def loop(target):
        below = [j for j in range(len(layers)) if log_v[j] <= target]
        if not below or below[0] == 0:  # never reached, or below it from the first layer on
            return math.nan
        j = below[0]
        a, b = log_v[j - 1], log_v[j]
        return layers[j - 1] + (a - target) / (a - b)

    got = np.array([float(_crossing(jnp.asarray(log_v), t, jnp.asarray(layers))) for t in levels])
    np.testing.assert_allclose(got, [loop(t) for t in levels], rtol=1e-15)
    assert np.isnan(got[[4, 5]]).all() and np.isfinite(got[:4]).all()


def test_observables_in_length_units(tmp_path):
    df = _synthetic(lam=3.0, lam_star=1.5, n=12)
    df = df.assign(y=df["n"] * 0.5).drop(columns="n")  # mm, bead diameter 0.5 mm
    r = fit_scene({"scene": "couette", "fidelity": "one_sided", "units": {"length": "mm", "bead_diameter": 0.5},
                   "data": {"velocity": {}}}, data={"velocity": df})
    q = r.observables["depth_half"]
    assert q.length_unit == "mm" and q.value_length == pytest.approx(0.5 * q.value)
    assert q.stderr_length == pytest.approx(0.5 * q.stderr)
    assert r.observables["lam"].value_length == pytest.approx(0.5 * r.values["lam"])


@pytest.mark.slow
def test_no_solution_is_not_success():
    """Data no symmetric solution can describe: a status that says so, never converged."""
    n = np.arange(8)
    v = np.exp(-0.05 * n)  # almost no decay: every coupling would have to be >= 1/2
    df = pd.DataFrame({"n": n, "v": v, "v_err": 0.01 * v})
    r = fit_scene({"scene": "couette", "fidelity": "symmetric", "data": {"velocity": {}},
                   "parameters": {"lam": {"value": 150.0, "min": 100.0, "max": 200.0},
                                  "lam_star": {"value": 150.0, "min": 100.0, "max": 200.0}}},
                  data={"velocity": df})
    assert r.status in ("no_solution", "not_converged")
    assert r.failed and not r.statistics.converged
    assert r.failure()


@pytest.mark.slow
def test_not_converged_is_reported():
    df = _synthetic(lam=3.0, lam_star=1.5, n=12)
    r = fit_scene({"scene": "couette", "fidelity": "symmetric", "options": {"max_steps": 1},
                   "data": {"velocity": {}}}, data={"velocity": df})
    assert r.status == "not_converged" and r.statistics.converged is False
    assert r.to_dict()["statistics"]["converged"] is False
    assert "maximum number of steps" in r.failure()


def test_bad_dataframe_names_column():
    df = _velocity_df().rename(columns={"v": "speed"})
    with pytest.raises(DataError, match="'v'"):
        fit_scene({"scene": "couette", "data": {"velocity": {}}}, data={"velocity": df})


def test_unknown_incline_parameter_is_bad_input():
    """Issue: `[parameters] zeta = { value = 0.1 }` in an incline scene ended as an internal error."""
    with pytest.raises(DataError, match="zeta"):
        fit_scene({**_fp_scene(), "parameters": {"zeta": {"value": 0.1}}}, base_dir=ROOT / "fits" / "forterre_pouliquen_2003")


def _fp_scene():
    import tomllib

    return tomllib.loads((ROOT / "fits" / "forterre_pouliquen_2003" / "scene.toml").read_text())


@pytest.mark.slow
def test_incline_published_law_recovered():
    r = fit_scene(ROOT / "fits" / "forterre_pouliquen_2003" / "scene.toml")
    assert r.values["L"] == pytest.approx(0.825, rel=1e-3)
    assert r.values["beta"] == pytest.approx(0.136, rel=2e-2)
    assert r.derived["theta_1_deg"].value == pytest.approx(20.90, abs=0.01)
    assert r.options["froude"] == "gh_cos"
    flow = r.curves["flow"]
    assert flow["Fr"][0] == pytest.approx(1.020, abs=5e-4)
    assert flow["h_over_h_stop"][0] == pytest.approx(7.50, abs=0.01)


@pytest.mark.slow
def test_incline_compare_families():
    t = compare_scene(ROOT / "fits" / "forterre_pouliquen_2003" / "scene.toml")
    fam = [m for d, m in zip(t["data"], t["model"]) if m in ("rational", "exponential", "power")]
    assert set(fam) == {"rational", "exponential", "power"}
    first = [m for m, rank in zip(t["model"], t["rank"]) if m in fam and rank == 1]
    assert first == ["rational"]  # the data were generated from the rational law


def test_lazy_import_keeps_jax_out():
    import subprocess
    import sys

    code = ("import sys, granjax, granjax.cli, granjax.scene._load; "
            "print(sorted(m for m in ('jax', 'matplotlib', 'pandas', 'scipy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
