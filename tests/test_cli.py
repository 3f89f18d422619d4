"""The granjax CLI on good input: fit/simulate/validate/compare, help, exit codes, figures with
their data, start-up without JAX."""

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from granjax.cli import main
from granjax.scene import schema

GOOD = Path(__file__).parent / "data" / "good"


@pytest.fixture(scope="module")
def couette_scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    for f in ("velocity.csv", "density.csv"):
        shutil.copy(GOOD / f, d / f)
    (d / "scene.toml").write_text(
        'scene = "couette"\nfidelity = "one_sided"\n[data.velocity]\npath = "velocity.csv"\n'
        '[data.density]\npath = "density.csv"\ncolumns = { rho = "solid_fraction" }\n')
    return d / "scene.toml"


def test_help_documents_everything(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for word in ("fit", "simulate", "validate", "compare", "result.json", "GRANJAX_CACHE_DIR",
                 "Exit codes", "profile_id", "error_model", "fidelity", "flow_rule", "h_start_law",
                 "profile_xi", "lam_link", "never deletes"):
        assert word in text, word


def test_no_command_is_usage_error(capsys):
    assert main([]) == 2


@pytest.mark.parametrize("value", ["0", "-2", "hot", "1.5"])
def test_bad_posterior_temperatures_are_usage_errors(value, couette_scene, tmp_path, capsys):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as exit_:  # argparse's usage error: exit 2
        main(["fit", str(couette_scene), "--out", str(out), "--posterior",
              "--posterior-temperatures", value])
    assert exit_.value.code == 2
    assert "--posterior-temperatures" in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize("value", ["0", "-0.01", "wide", "nan", "inf"])
def test_bad_posterior_cutoff_width_is_a_usage_error(value, couette_scene, tmp_path, capsys):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as exit_:
        main(["fit", str(couette_scene), "--out", str(out), "--posterior", "--posterior-cutoff-width", value])
    assert exit_.value.code == 2
    assert "--posterior-cutoff-width" in capsys.readouterr().err and not out.exists()


def test_posterior_cutoff_width_default_is_the_library_s():
    from granjax.cli import _parser
    from granjax.scene._posterior import CUTOFF_WIDTH

    args = _parser().parse_args(["fit", "scene.toml"])
    assert args.posterior_cutoff_width == CUTOFF_WIDTH
    assert _parser().parse_args(["fit", "s.toml", "--posterior-cutoff-width", "0.05"]).posterior_cutoff_width == 0.05


@pytest.mark.slow
def test_fit_writes_result_and_figures_with_their_data(couette_scene, tmp_path, capsys):
    import jsonschema
    import numpy as np

    out = tmp_path / "res"
    assert main(["fit", str(couette_scene), "--out", str(out)]) == 0
    d = json.loads((out / "result.json").read_text())
    jsonschema.validate(d, schema("result"))
    assert d["options"]["fidelity"] == "one_sided"
    assert set(d["parameters"]) == {"log_v0", "lam", "lam_star", "rho_cp", "a"}
    assert "sigma" in d["derived"] and "depth_half" in d["observables"]
    for f in ("velocity.csv", "density.csv", "model.csv"):
        assert (out / f).exists()
    pngs = sorted(out.glob("*.png"))
    assert {p.stem for p in pngs} >= {"couette_velocity", "couette_regime", "couette_density", "correlation"}
    for png in pngs:  # every figure has its data, in long form
        rows = (png.with_suffix(".csv")).read_text().splitlines()
        assert rows[0] == "panel,series,x,y,y_err" and len(rows) > 2
    # the figure's data points are the table's
    import csv

    vel = list(csv.DictReader(open(out / "velocity.csv")))
    fig = [r for r in csv.DictReader(open(out / "couette_velocity.csv")) if r["series"] == "data"]
    assert [float(r["y"]) for r in fig] == [float(r["v"]) for r in vel]
    assert [float(r["y_err"]) for r in fig] == [float(r["v_err_used"]) for r in vel]
    band = [r for r in csv.DictReader(open(out / "couette_velocity.csv")) if r["series"].startswith("model")]
    assert band and all(r["y_err"] != "" for r in band)
    assert np.isfinite([float(r["y"]) for r in band]).all()


def test_validate_and_simulate(couette_scene, tmp_path, capsys):
    assert main(["validate", str(couette_scene)]) == 0
    assert "valid couette scene" in capsys.readouterr().out
    out = tmp_path / "sim"
    assert main(["simulate", str(couette_scene), "--out", str(out), "--no-plots"]) == 0
    d = json.loads((out / "result.json").read_text())
    assert d["status"] == "simulate"
    assert (out / "model.csv").exists()


@pytest.mark.slow
def test_compare_ranks(couette_scene, tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", str(couette_scene), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "exponential" in text and "gaussian" in text and "granjax one_sided" in text
    assert (out / "compare.csv").exists()
    flat = " ".join(text.split())  # the AIC convention, stated under the table (issue 40)
    assert ("(AIC = -2 ln L + 2k, BIC = -2 ln L + k ln n, with -2 ln L = chi2 where the error bars are given, "
            "n ln(raw chi2/n) per table whose error scale is estimated") in flat


def test_failed_fit_exits_1_and_says_why(tmp_path, capsys):
    for f in ("velocity.csv",):
        shutil.copy(GOOD / f, tmp_path / f)
    (tmp_path / "scene.toml").write_text('scene = "couette"\nfidelity = "symmetric"\n[options]\nmax_steps = 1\n'
                                         '[data.velocity]\npath = "velocity.csv"\n')
    out = tmp_path / "out"
    rc = main(["fit", str(tmp_path / "scene.toml"), "--out", str(out), "--no-plots", "-q"])
    err = " ".join(capsys.readouterr().err.split())  # wrapped to the terminal
    assert rc == 1 and "did not converge" in err and "Traceback" not in err
    d = json.loads((out / "result.json").read_text())
    assert d["statistics"]["converged"] is False and d["statistics"]["status"] == "not_converged"


def test_console_script_module_runs():
    r = subprocess.run([sys.executable, "-m", "granjax.cli", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and "granjax" in r.stdout


@pytest.mark.parametrize("argv", [["--help"], ["validate", "SCENE"], ["fit", "missing.toml"], ["bogus"]])
def test_no_jax_for_what_needs_none(argv, couette_scene):
    """--help, validate, argument and schema errors import neither JAX nor matplotlib."""
    argv = [str(couette_scene) if a == "SCENE" else a for a in argv]
    code = ("import sys\nfrom granjax.cli import main\n"
            "try:\n    main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
            "bad = [m for m in ('jax', 'jaxlib', 'matplotlib', 'pandas', 'scipy') if m in sys.modules]\n"
            "sys.stderr.write('HEAVY=' + ','.join(bad) + '\\n')\n")
    r = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True)
    assert "HEAVY=\n" in r.stderr, r.stderr


@pytest.mark.slow
def test_posterior_of_a_bundled_scene(tmp_path, capsys):
    """``granjax fit --posterior`` on a bundled scene: posterior.csv (long form) holds the draws
    that result.json summarises; the chains have mixed (r_hat < 1.01) without divergences; the
    corner plot has its CSV; the posterior mean sits within 3 sd of the least-squares value."""
    import csv

    import numpy as np

    scene = Path(__file__).resolve().parents[1] / "fits" / "guillard2016_shear" / "scene.toml"
    out = tmp_path / "post"
    rc = main(["fit", str(scene), "--out", str(out), "--fidelity", "one_sided", "--posterior",
               "--posterior-samples", "500", "--no-progress"])
    printed = capsys.readouterr()
    assert rc == 0, printed.err
    res = json.loads((out / "result.json").read_text())
    post = res["posterior"]
    # the printed report has the posterior block: every parameter with its r_hat and ESS
    block = printed.out[printed.out.index("[[posterior]]"):]
    for name in ("log_v0", "lam", "lam_star"):
        line = next(x for x in block.splitlines() if x.strip().startswith(name + " ="))
        assert f"r_hat {post['summary'][name]['r_hat']:.3f}" in line and "ess_bulk" in line
    assert (out / "posterior.png").is_file() and (out / "posterior.csv").is_file()
    with open(out / "posterior.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert {"panel", "series", "x", "y", "y_err"} <= set(rows[0])
    for name in ("log_v0", "lam", "lam_star"):
        s = post["summary"][name]
        assert s["r_hat"] < 1.01, (name, s)
        y = np.array([float(r["y"]) for r in rows if r["panel"] == name])
        assert y.size >= 500
        assert np.isclose(y.mean(), s["mean"], rtol=1e-9) and np.isclose(y.std(ddof=1), s["sd"], rtol=1e-6)
        best = res["parameters"][name]
        assert abs(s["mean"] - best["value"]) < 3 * s["sd"]
    assert sum(post["divergences"]) == 0 if isinstance(post["divergences"], list) else post["divergences"] == 0
    # auto: the NUTS chains agreed, so no replica exchange
    assert post["temperatures"] == [1.0] and post["why"] is None
    assert post["cutoff_width"] is None  # no cutoff constraints in a Couette scene


@pytest.mark.slow
def test_posterior_of_a_batch_is_refused_but_a_joint_incline_fit_is_sampled(tmp_path, capsys):
    """A Couette table of several profiles is a batch of separate fits: ``--posterior`` exits 2
    before fitting, nothing written. An incline scene fits its profiles jointly (one fit), so
    fits/pouliquen_collapse_joint (flow and h_stop tables, cutoff constraints) gets one posterior."""
    import csv

    rows = (GOOD / "velocity.csv").read_text().splitlines()
    batch = tmp_path / "batch"
    batch.mkdir()
    (batch / "velocity.csv").write_text("\n".join([rows[0] + ",profile_id"] + [r + ",A" for r in rows[1:]]
                                                  + [r + ",B" for r in rows[1:]]) + "\n")
    (batch / "scene.toml").write_text('scene = "couette"\nfidelity = "one_sided"\n'
                                      '[data.velocity]\npath = "velocity.csv"\n')
    out = tmp_path / "never"
    assert main(["fit", str(batch / "scene.toml"), "--out", str(out), "--posterior", "-q"]) == 2
    assert "each fitted on its own" in capsys.readouterr().err and not out.exists()

    scene = Path(__file__).resolve().parents[1] / "fits" / "pouliquen_collapse_joint" / "scene.toml"
    out = tmp_path / "joint"
    assert main(["fit", str(scene), "--out", str(out), "--posterior", "--no-plots", "-q"]) == 0
    res = json.loads((out / "result.json").read_text())
    post = res["posterior"]
    free = {k for k, p in res["parameters"].items() if p["vary"]}
    assert set(post["summary"]) == free == {"mu_1", "mu_2", "L", "beta"}
    assert post["cutoff_width"] == 0.01 and sum(post["divergences"]) == 0
    assert all(s["r_hat"] < 1.01 for s in post["summary"].values()), post["summary"]
    with open(out / "posterior.csv", newline="", encoding="utf-8") as f:
        assert {r["panel"] for r in csv.DictReader(f)} == free


@pytest.mark.slow
def test_posterior_of_the_bimodal_bundled_scene(tmp_path, capsys):
    """fits/dem_shear_U0.5 with the velocity floor fixed at 1.354e-5 (the error rule's first floor
    of these data, 1.4826 median |v| of the deepest quarter; a number is used as it is, not
    refined from the fit), under flat priors, has two modes (lam at its bound 200 with lam_star
    ~0.7; lam ~1.6 with lam_star from 2 up to its bound): the NUTS chains disagree, ``auto``
    samples again with replica exchange, and then every chain visits both modes and they agree.
    (With the floor refined from the fit, 9.2e-5, the NUTS chains agree: ``why`` is None.)
    The fit at ``--fidelity one_sided``, the fidelity the scene's ``auto`` chooses here: the same
    fit and, from it, the same posterior bit for bit (compared: result.json's parameters and
    posterior, posterior.csv), without the symmetric and coupled fits that ``auto`` adds."""
    import csv
    import shutil

    import numpy as np

    folder = tmp_path / "scene"
    shutil.copytree(Path(__file__).resolve().parents[1] / "fits" / "dem_shear_U0.5", folder)
    scene = folder / "scene.toml"
    text = scene.read_text()
    assert 'floor = "auto"' in text
    scene.write_text(text.replace('floor = "auto"', "floor = 1.354e-5"))
    out = tmp_path / "post"
    assert main(["fit", str(scene), "--out", str(out), "--fidelity", "one_sided", "--posterior", "-q"]) == 0
    res = json.loads((out / "result.json").read_text())
    post = res["posterior"]
    assert post["why"].startswith("NUTS alone: r_hat") and len(post["temperatures"]) == 8
    # A few divergent transitions, not none: their count follows the chains' exact paths, which
    # change with the seed and with the last bits of the fit the chains start from (measured on
    # this scene: seeds 0, 1, 2 gave 0, 4, 0 before the fit engine's paused first run, which
    # moved a from 4e-14 onto its bound 0 and the other values by 6e-14, and 7, 0, 3 after).
    # A sampler that does not fit the geometry diverges in a large share of its transitions;
    # at most 0.5 % of the draws (20 of 4,000) is that test.
    assert sum(post["divergences"]) <= 0.005 * post["num_chains"] * post["num_samples"], post["divergences"]
    # R-hat below 1.03, not 1.01: two modes with a weight of about 0.13 in the second, which a
    # chain enters and leaves only a few dozen times in 1,000 draws, leave the largest R-hat
    # between 1.009 and 1.023 after replica exchange (measured, seeds 0-5 where the NUTS chains
    # disagreed: before one chain per call and one exchange scan, 1.0094 (seed 0), 1.0125,
    # 1.0229, 1.0155; after, 1.0200 (seed 0), 1.0195, 1.0111, 1.0129); 1.01 held for seed 0 by
    # chance. The result notes an r_hat >= 1.01 to the user (_posterior.mixing_notes); what this
    # test holds is that the chains agree to 3 % and that each visits both modes (below)
    assert all(s["r_hat"] < 1.03 for s in post["summary"].values()), post["summary"]
    with open(out / "posterior.csv", newline="", encoding="utf-8") as f:
        rows = [r for r in csv.DictReader(f) if r["panel"] == "lam_star"]
    for chain in {r["series"] for r in rows}:
        y = np.array([float(r["y"]) for r in rows if r["series"] == chain])
        assert y.size == 1000 and 0.02 < (y > 2).mean() < 0.5, (chain, (y > 2).mean())


# --------------------------------------------------------------------------------------------
# issue 40: the report says which chi2 it prints, its AIC convention, and what its steps count


def _piv_scene(tmp_path, extra=""):
    rows = [(2.0 * i, 40.0 * math.exp(-i / 1.8) * (1 + 0.06 * math.sin(3.7 * i))) for i in range(20)]
    (tmp_path / "piv.csv").write_text("depth_mm,u_mm_s\n" + "".join(f"{y},{v:.6f}\n" for y, v in rows))
    scene = tmp_path / "scene.toml"
    scene.write_text('scene = "couette"\nfidelity = "one_sided"\n[units]\nlength = "mm"\nbead_diameter = 2.0\n'
                     '[data.velocity]\npath = "piv.csv"\ncolumns = { y = "depth_mm", v = "u_mm_s" }\n'
                     'error_model = { relative = 0.05, floor = 0.05 }\n' + extra)
    return scene


def test_report_with_an_estimated_scale_says_which_chi2_and_the_aic_convention(tmp_path, capsys):
    scene = _piv_scene(tmp_path)
    assert main(["fit", str(scene), "--out", str(tmp_path / "out"), "--no-plots", "--no-progress"]) == 0
    text = capsys.readouterr().out
    res = json.loads((tmp_path / "out" / "result.json").read_text())
    st, s = res["statistics"], res["tables"]["velocity"]["errors"]["scale"]
    assert st["absolute_sigma"] is False and st["chi2"] == pytest.approx(st["dof"])  # scaled: chi2 = dof
    assert st["chi2_raw"] == pytest.approx(st["chi2"] * s ** 2, rel=1e-9)
    assert (f"chi2 = {st['chi2']:.6g} (with the estimated error scale s = {s:.4g}; raw chi2 = "
            f"{st['chi2_raw']:.6g}), dof = {st['dof']}") in text
    # the convention printed is the one computed: n ln(raw chi2 / n) + 2k (no refined weights here)
    n, k = st["n_points"], st["n_free"]
    assert st["aic"] == pytest.approx(n * math.log(st["chi2_raw"] / n) + 2 * k, rel=1e-9)
    assert ("(AIC = -2 ln L + 2k, BIC = -2 ln L + k ln n, with -2 ln L = n ln(chi2/n) with the raw chi2 "
            "(error scale estimated), without the Gaussian normalisation constant)") in text


def test_report_steps_over_the_solvers_two_runs(tmp_path, capsys):
    """max_steps = 2 gave "4 steps": the count is of the first run and its retry from the start."""
    scene = _piv_scene(tmp_path, "[options]\nmax_steps = 2\n")
    assert main(["fit", str(scene), "--out", str(tmp_path / "out"), "--no-plots", "--no-progress"]) == 1
    cap = capsys.readouterr()
    res = json.loads((tmp_path / "out" / "result.json").read_text())
    assert res["statistics"]["n_steps"] == 4
    assert "4 steps over 2 runs: the first and a retry from the start, each at most max_steps" in cap.out
    assert "after 4 steps over 2 runs" in " ".join(cap.err.split())
