"""Execute every notebook in notebooks/ top to bottom and check what it prints.

Notebooks run with the repository root as working directory (they find fits/ in the working
directory or a parent of it, else beside the installed granjax package), and once copied into a
folder outside the repository. A cell error fails the test. The last cell of each notebook prints
one line ``NOTEBOOK_SUMMARY {json}`` of its key numbers; the tests check them against independent
expectations (a fit in this process, the published constants, a finite difference). Each
notebook's wall time is printed (run with ``-s``); nothing about speed is asserted.
"""

import json
import math
import shutil
import time
import tomllib
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
NAMES = {"01_couette_fit", "02_incline_collapse", "03_speed_vs_error", "04_posterior_and_gradients"}
PREFIX = "NOTEBOOK_SUMMARY "


def execute(path, cwd):
    """Run the notebook at ``path`` in ``cwd``; return (summary dict, elapsed seconds)."""
    nb = nbformat.read(path, as_version=4)
    # the per-cell timeout only guards against a hang: on a fresh machine (CI) the first fit of a
    # joint scene compiles its programs (minutes on 2 cores); speed is reported, not asserted
    client = nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                                     resources={"metadata": {"path": str(cwd)}})
    t = time.perf_counter()
    client.execute()  # raises CellExecutionError on the first failing cell
    elapsed = time.perf_counter() - t
    print(f"{path.name} (in {cwd}): {elapsed:.1f} s")
    lines = [line for cell in nb.cells if cell.cell_type == "code" for out in cell.get("outputs", [])
             if out.get("output_type") == "stream" for line in out.get("text", "").splitlines()
             if line.startswith(PREFIX)]
    assert len(lines) == 1, f"{path.name} printed {len(lines)} summary lines"
    return json.loads(lines[0][len(PREFIX):]), elapsed


_RUNS: dict = {}
# the runs are shared by the tests of this module: make test runs a test file on one
# pytest-xdist worker (--dist loadfile), so each is computed once, not once per worker


def summary(stem):
    """The summary of notebook ``stem`` run from the repository root (run once per session)."""
    if stem not in _RUNS:
        _RUNS[stem] = execute(ROOT / "notebooks" / f"{stem}.ipynb", ROOT)
    return _RUNS[stem]


def close(a, b, rel=1e-8, abs_=0.0):
    return math.isclose(a, b, rel_tol=rel, abs_tol=abs_)


def test_notebooks_exist_and_are_clean():
    assert NAMES <= {p.stem for p in NOTEBOOKS}
    for p in NOTEBOOKS:
        nb = nbformat.read(p, as_version=4)
        assert nb.metadata["kernelspec"]["name"] == "python3"
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert not cell.get("outputs") and cell.get("execution_count") is None, \
                    f"{p.name} is stored with outputs"
            assert "/work/" not in cell.source and "../" not in cell.source, p.name  # no path outside the repository


@pytest.fixture(scope="module")
def shear_fit():
    import granjax

    return granjax.fit_scene(ROOT / "fits" / "dem_shear_U0.1" / "scene.toml")


@pytest.mark.slow
def test_01_couette_matches_fit_scene(shear_fit):
    s, _ = summary("01_couette_fit")
    t = shear_fit.tests["shared_lambda"]
    assert s["verdict"] == t["verdict"]
    assert s["testable"] == t["testable"]
    assert s["method"] == t["method"]
    assert close(s["p_value"], t["p_value"]) and close(s["statistic"], t["statistic"], abs_=1e-9)
    assert close(s["lam_v"], t["lam_v"]["value"]) and close(s["lam_rho"], t["lam_rho"]["value"])
    assert s["status"] == shear_fit.status and s["fidelity"] == shear_fit.options["fidelity"]
    assert close(s["chi2"], shear_fit.statistics.chi2)
    # the hand-written residuals with the scene's error bars land on the scene's optimum
    assert close(s["own_chi2"], s["chi2"], rel=1e-6)
    assert close(s["own_lam_star"], s["lam_star"], rel=1e-5)
    assert 0.0 <= s["p_value"] <= 1.0 and s["statistic"] >= 0.0


@pytest.mark.slow
def test_02_incline_matches_fit_scene_and_published():
    import granjax

    s, _ = summary("02_incline_collapse")
    for key, folder in (("collapse", "pouliquen_collapse_joint"), ("hysteresis", "pouliquen_forterre2002_hysteresis"),
                        ("chute", "dem_chute_flows")):
        res = granjax.fit_scene(ROOT / "fits" / folder / "scene.toml")
        assert set(s[key]) == set(res.parameters)
        for name, (value, err) in s[key].items():
            p = res.parameters[name]
            assert close(value, p.value), (key, name)
            assert (err is None) == (p.stderr is None) and (err is None or close(err, p.stderr)), (key, name)
    assert s["collapse_status"] == "converged"
    # the generated tables come from the published laws: the fits recover them within 3 sigma
    pub = tomllib.loads((ROOT / "fits/pouliquen_collapse_joint/parameters.toml").read_text())
    pub = pub["forterre_pouliquen_2003_glass"]
    beta, beta_err = s["collapse"]["beta"]
    L, L_err = s["collapse"]["L"]
    assert abs(beta - pub["beta"]) < 3 * beta_err and abs(L - pub["L_mm"]) < 3 * L_err
    mu_1, mu_1_err = s["collapse"]["mu_1"]
    assert abs(mu_1 - math.tan(math.radians(pub["delta_1_deg"]))) < 3 * mu_1_err
    assert close(s["collapse_theta_deg"][0], math.degrees(math.atan(mu_1)), rel=1e-10)
    hyst = tomllib.loads((ROOT / "fits/pouliquen_forterre2002_hysteresis/parameters.toml").read_text())
    hyst = hyst["pouliquen_forterre_2002_glass"]
    th3, th3_err = s["hysteresis_theta_3_deg"]
    assert abs(th3 - hyst["delta_3_deg"]) < 3 * th3_err
    assert s["hysteresis"]["mu_3"][0] > s["hysteresis"]["mu_1"][0]  # h_start above h_stop
    assert {"incline_collapse", "incline_h_stop"} <= set(s["figures"])


@pytest.mark.slow
def test_03_speed_vs_error_orders():
    s, _ = summary("03_speed_vs_error")
    e = s["fidelity_error"]
    assert e["coupled@0.5"] == 0.0 and e["coupled@2.5"] == 0.0
    # the closed form is worse than the recursion, and both worse at strong coupling
    for lam_star in ("0.5", "2.5"):
        assert e[f"one_sided@{lam_star}"] >= e[f"symmetric@{lam_star}"] > 0
    assert e["one_sided@2.5"] > 10 * e["one_sided@0.5"]
    assert s["optimizer_converged"]["lm"] and s["optimizer_error"]["lm"] < 1e-6
    assert s["optimizer_steps"]["lm"] < s["optimizer_steps"]["lbfgs"]
    assert all(t > 0 for t in s["times_s"].values())


@pytest.mark.slow
def test_04_posterior_and_gradients():
    s, _ = summary("04_posterior_and_gradients")
    # jax.grad through least_squares agrees with the central finite difference
    assert len(s["gradient_check"]) == 3
    for c in s["gradient_check"]:
        assert math.isclose(c["jax.grad"], c["finite difference"], rel_tol=1e-4), c
    # the hand-written fit with the scene's error bars is the scene's fit
    for k, (value, err) in s["ls"].items():
        assert close(value, s["scene"][k][0], rel=1e-6) and close(err, s["scene"][k][1], rel=1e-6), k
    for k in ("lam", "lam_star"):
        best, se = s["ls"][k]
        post = s["posterior"][k]
        assert abs(post["mean"] - best) < 3 * post["sd"], k
        assert 0.5 * se < post["sd"] < 2.5 * se, k
        assert post["q3%"] < best < post["q97%"] and post["r_hat"] < 1.1, k
        lo, hi = s["profile_1sigma"][k]
        assert lo < best < hi and 0.5 * se < (hi - lo) / 2 < 2 * se, k
    assert close(s["stderr_lam"], s["ls"]["lam"][1])


@pytest.mark.slow
def test_notebook_runs_copied_out_of_the_repository(tmp_path):
    """A notebook copied into a folder outside the repository finds the data and gives the same
    numbers as in the repository."""
    assert not tmp_path.resolve().is_relative_to(ROOT)
    stem = "02_incline_collapse"
    copy = tmp_path / f"{stem}.ipynb"
    shutil.copy(ROOT / "notebooks" / copy.name, copy)
    out, _ = execute(copy, tmp_path)
    ref, _ = summary(stem)
    assert out["collapse"] == ref["collapse"] and out["hysteresis"] == ref["hysteresis"]
