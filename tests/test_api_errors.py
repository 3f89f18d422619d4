"""Typed errors in the public API (issue 38): a bad argument of fit_scene, simulate_scene,
compare_scene, couette.profile/density, fit.Param, fit.least_squares/fit_batch or
SceneResult.write raises a GranjaxError subclass that names it, in one short sentence, before
any fit starts and before anything is written."""

import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import granjax
from granjax import DataError, GranjaxError, OutputError, ParameterError, couette
from granjax.fit import Param, fit_batch, least_squares
from granjax.scene import compare_scene, fit_scene, simulate_scene

GOOD = Path(__file__).parent / "data" / "good"
SCENE = 'scene = "couette"\nfidelity = "one_sided"\n[data.velocity]\npath = "velocity.csv"\n'

X = np.linspace(0.0, 1.0, 6)
Y = 2.0 * X


def _line(values, x, y):
    return values["a"] * x - y


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A scene of one profile, one of a table of two profiles, and a SceneResult (no fit)."""
    d = tmp_path_factory.mktemp("lab")
    shutil.copy(GOOD / "velocity.csv", d / "velocity.csv")
    (d / "scene.toml").write_text(SCENE)
    lines = (GOOD / "velocity.csv").read_text().strip().splitlines()
    rows = [f"{pid},{line}" for pid in ("a", "b") for line in lines[1:]]
    (d / "two.csv").write_text("\n".join([f"profile_id,{lines[0]}", *rows]) + "\n")
    (d / "two.toml").write_text(SCENE.replace("velocity.csv", "two.csv"))
    result = simulate_scene(d / "scene.toml")
    return SimpleNamespace(scene=d / "scene.toml", two=d / "two.toml", result=result)


@pytest.fixture
def engine_calls(monkeypatch):
    """Every entry point that fits (or samples) raises if called, and is counted."""
    from granjax.fit import _batch, _least_squares
    from granjax.scene import _posterior
    from granjax.scene.kinds.couette import _model as _couette
    from granjax.scene.kinds.incline import _model as _incline

    calls = []

    def forbid(name):
        def run(*args, **kwargs):
            calls.append(name)
            raise AssertionError(f"{name} ran: the error must come before any fitting")

        return run

    for module, name in ((_couette, "fit"), (_couette, "compare"), (_incline, "fit"), (_incline, "compare"),
                         (_posterior, "attach_posterior"), (_least_squares, "_core"), (_batch, "_core"),
                         (_batch, "_fit_sharded")):
        monkeypatch.setattr(module, name, forbid(f"{module.__name__}.{name}"))
    return calls


def _fit(**kw):
    return lambda lab: fit_scene(lab.scene, progress=False, **kw)


def _ls(residuals=_line, params=None, **kw):
    return lambda lab: least_squares(residuals, {"a": 1.0} if params is None else params, args=(X, Y), **kw)


def _profile(n=(0, 1, 2), **kw):
    kw = {"lam": 2.0, "lam_star": 1.0, **kw}
    return lambda lab: couette.profile(np.asarray(n) if isinstance(n, tuple) else n, **kw)


P = ParameterError
CASES = [
    # fit_scene's data: a dict of tables, else a DataError (was a bare ValueError/TypeError)
    *[pytest.param(_fit(data=d), DataError, ["data must be a dict"], id=f"data-{i}")
      for i, d in enumerate(("x", [1, 2], 5))],
    # fit_scene: posterior, fidelity and progress, checked before the scene is even read
    pytest.param(_fit(posterior="yes"), P, ["posterior", "'yes'", "num_samples", "cutoff_width"], id="posterior-str"),
    pytest.param(_fit(posterior=1), P, ["posterior", "True, None or a dict"], id="posterior-int"),
    pytest.param(_fit(posterior=[("num_samples", 10)]), P, ["posterior", "a list"], id="posterior-pairs"),
    pytest.param(_fit(posterior={"bogus": 1}), P,
                 ["unknown posterior option 'bogus'", "num_warmup", "num_samples", "num_chains", "seed",
                  "temperatures", "cutoff_width"], id="posterior-unknown-key"),
    pytest.param(_fit(posterior={"num_sample": 10}), P, ["'num_sample'", "did you mean 'num_samples'"],
                 id="posterior-typo-key"),
    pytest.param(_fit(posterior={3: 1}), P, ["unknown posterior option 3"], id="posterior-int-key"),
    pytest.param(_fit(posterior={"num_samples": 0}), P, ["num_samples", "whole number", "1,000,000"],
                 id="num_samples-0"),
    pytest.param(_fit(posterior={"num_samples": 10**7}), P, ["num_samples", "1,000,000"], id="num_samples-huge"),
    pytest.param(_fit(posterior={"num_warmup": 2.5}), P, ["num_warmup", "whole number", "2.5"], id="num_warmup-float"),
    pytest.param(_fit(posterior={"num_warmup": True}), P, ["num_warmup", "True"], id="num_warmup-bool"),
    pytest.param(_fit(posterior={"num_chains": 0}), P, ["num_chains", "whole number"], id="num_chains-0"),
    pytest.param(_fit(posterior={"seed": "a"}), P, ["seed", "whole number"], id="seed-str"),
    pytest.param(_fit(posterior={"seed": 2**70}), P, ["seed", "64-bit"], id="seed-huge"),
    pytest.param(_fit(posterior={"temperatures": "hot"}), P, ["temperatures", "'auto'", "'hot'"], id="temps-str"),
    pytest.param(_fit(posterior={"temperatures": 0}), P, ["temperatures", "replicas", "1 to 64"], id="temps-0"),
    pytest.param(_fit(posterior={"temperatures": 1000}), P, ["temperatures", "1 to 64"], id="temps-huge"),
    pytest.param(_fit(posterior={"temperatures": [1.0, 2.0]}), P, ["temperatures", "start at 1", "(0, 1]"],
                 id="temps-ladder"),
    pytest.param(_fit(posterior={"cutoff_width": 0}), P, ["cutoff_width", "> 0", "<= 1"], id="cutoff-0"),
    pytest.param(_fit(posterior={"cutoff_width": math.nan}), P, ["cutoff_width", "nan"], id="cutoff-nan"),
    pytest.param(_fit(posterior={"cutoff_width": math.inf}), P, ["cutoff_width", "inf"], id="cutoff-inf"),
    pytest.param(_fit(posterior={"cutoff_width": 5.0}), P, ["cutoff_width", "<= 1", "5.0"], id="cutoff-too-wide"),
    pytest.param(_fit(posterior={"cutoff_width": "wide"}), P, ["cutoff_width", "'wide'"], id="cutoff-str"),
    pytest.param(_fit(fidelity="exact"), P, ["fidelity", "'exact'", "'one_sided'", "'auto'"], id="fidelity-unknown"),
    pytest.param(_fit(fidelity=3), P, ["fidelity", "got 3"], id="fidelity-int"),
    pytest.param(lambda lab: fit_scene(lab.scene, progress="yes"), P, ["progress", "True, False or None", "'yes'"],
                 id="progress-str"),
    pytest.param(lambda lab: fit_scene(lab.scene.parent / "missing.toml", posterior="yes"), P, ["posterior"],
                 id="posterior-before-reading"),
    pytest.param(lambda lab: fit_scene(lab.two, progress=False, posterior=True), DataError,
                 ["posterior samples one fit", "2 profile(s)"], id="posterior-multi-profile"),
    pytest.param(lambda lab: simulate_scene(lab.scene, fidelity="auto"), P, ["simulate_scene", "fidelity", "'auto'"],
                 id="simulate-fidelity"),
    pytest.param(lambda lab: compare_scene(lab.scene, progress=2), P, ["compare_scene", "progress"],
                 id="compare-progress"),
    # couette.profile and density: the argument is named
    pytest.param(_profile(n=None), P, ["n must be integer layer indices", "None"], id="profile-n-None"),
    pytest.param(_profile(n="abc"), P, ["n must be integer layer indices", "'abc'"], id="profile-n-str"),
    pytest.param(_profile(lam="a"), P, ["lam must be a real number", "'a'"], id="profile-lam-str"),
    pytest.param(_profile(lam_star=None), P, ["lam_star must be a real number", "None"], id="profile-lam_star-None"),
    pytest.param(_profile(log_v0="a"), P, ["log_v0", "real number"], id="profile-log_v0-str"),
    pytest.param(_profile(lam=True), P, ["lam must be a real number", "True"], id="profile-lam-bool"),
    pytest.param(_profile(lam=2 + 1j), P, ["lam must be a real number"], id="profile-lam-complex"),
    pytest.param(_profile(fidelity=None), P, ["fidelity", "'one_sided'"], id="profile-fidelity-None"),
    pytest.param(_profile(wall_at="a"), P, ["wall_at", "whole number"], id="profile-wall_at-str"),
    pytest.param(_profile(wall_at=4.5), P, ["wall_at", "whole number", "4.5"], id="profile-wall_at-float"),
    pytest.param(_profile(tail=None), P, ["tail", "whole number"], id="profile-tail-None"),
    pytest.param(_profile(n_layers="a"), P, ["n_layers", "whole number"], id="profile-n_layers-str"),
    pytest.param(lambda lab: couette.density("a", rho_cp=1.0, a=0.5), P, ["density: phi", "real number"],
                 id="density-phi-str"),
    pytest.param(lambda lab: couette.density(np.ones(3), rho_cp=None, a=0.5), P, ["density: rho_cp", "None"],
                 id="density-rho_cp-None"),
    # fit.Param: wrong types at construction; bad values where it is used, with its name
    pytest.param(lambda lab: Param("a"), P, ["Param", "value must be a real number", "'a'"], id="param-str"),
    pytest.param(lambda lab: Param(None), P, ["Param", "value", "None"], id="param-None"),
    pytest.param(lambda lab: Param([1.0, 2.0]), P, ["Param", "value", "a list"], id="param-list"),
    pytest.param(lambda lab: Param(np.array([1.0])), P, ["Param", "array of shape (1,)"], id="param-vector"),
    pytest.param(lambda lab: Param(True), P, ["Param", "value", "True"], id="param-bool"),
    pytest.param(lambda lab: Param(1.0, min="a"), P, ["Param", "min", "'a'"], id="param-min-str"),
    pytest.param(lambda lab: Param(1.0, max=[2.0]), P, ["Param", "max", "a list"], id="param-max-list"),
    pytest.param(lambda lab: Param(1.0, vary="no"), P, ["Param", "vary must be True or False"], id="param-vary-str"),
    pytest.param(_ls(params={"a": Param(1.0, min=2.0, max=1.0)}), P, ["'a'", "min < max"], id="param-min-gt-max"),
    pytest.param(_ls(params={"a": Param(math.nan)}), P, ["'a'", "finite", "nan"], id="param-nan"),
    pytest.param(_ls(params={"a": Param(5.0, max=1.0)}), P, ["'a'", "outside its bounds"], id="param-out-of-bounds"),
    # least_squares: residuals, params and options
    pytest.param(_ls(residuals=None), P, ["residuals must be a function", "None"], id="ls-residuals-None"),
    pytest.param(_ls(residuals="r"), P, ["residuals must be a function", "'r'"], id="ls-residuals-str"),
    pytest.param(_ls(residuals=lambda v, x, y: "abc"), P, ["residuals must return", "numeric array", "'abc'"],
                 id="ls-returns-str"),
    pytest.param(_ls(residuals=lambda v, x, y: None), P, ["residuals must return", "None"], id="ls-returns-None"),
    pytest.param(_ls(residuals=lambda v, x, y: {"r": x}), P, ["residuals must return", "a dict"], id="ls-returns-dict"),
    pytest.param(_ls(residuals=lambda v: v["a"]), P, ["cannot be called as residuals(values, *args)", "2 argument"],
                 id="ls-arity"),
    pytest.param(_ls(params=[1.0]), P, ["params must be a non-empty dict", "a list"], id="ls-params-list"),
    pytest.param(_ls(params={}), P, ["params must be a non-empty dict", "empty"], id="ls-params-empty"),
    pytest.param(_ls(params={"a": "a"}), P, ["parameter 'a'", "Param or a real number", "'a'"], id="ls-param-str"),
    pytest.param(_ls(params={"a": None}), P, ["parameter 'a'", "None"], id="ls-param-None"),
    pytest.param(_ls(params={1: 1.0}), P, ["parameter names must be strings"], id="ls-param-name"),
    pytest.param(_ls(method=3), P, ["method must be one of", "'lm'"], id="ls-method-int"),
    pytest.param(_ls(f_scale="a"), P, ["f_scale", "'a'"], id="ls-f_scale-str"),
    pytest.param(_ls(max_steps=2.5), P, ["max_steps", "whole number", "2.5"], id="ls-max_steps-float"),
    pytest.param(_ls(rtol="tight"), P, ["rtol", "'tight'"], id="ls-rtol-str"),
    pytest.param(_ls(learning_rate=-1.0), P, ["learning_rate", "> 0"], id="ls-learning_rate-negative"),
    pytest.param(_ls(absolute_sigma="no"), P, ["absolute_sigma", "True or False"], id="ls-absolute_sigma-str"),
    pytest.param(lambda lab: fit_batch(None, {"a": 1.0}, (np.stack([X, X]), np.stack([Y, Y]))), P,
                 ["residuals must be a function"], id="fit_batch-residuals-None"),
    pytest.param(lambda lab: fit_batch(_line, {"a": 1.0}, (np.stack([X, X]), np.stack([Y, Y])), max_steps="a"), P,
                 ["max_steps"], id="fit_batch-max_steps-str"),
    # SceneResult.write: checked before anything is written
    pytest.param(lambda lab: lab.result.write(None), OutputError, ["output folder", "path", "None"], id="write-None"),
    pytest.param(lambda lab: lab.result.write(3), OutputError, ["output folder", "path", "int"], id="write-int"),
    pytest.param(lambda lab: lab.result.write(lab.scene.parent / "out", figures=True), P,
                 ["figures", "function", "bool"], id="write-figures"),
]


@pytest.mark.parametrize("call, error, words", CASES)
def test_bad_argument_raises_a_typed_error_before_any_fit(call, error, words, lab, engine_calls):
    before = sorted(p.name for p in lab.scene.parent.iterdir())
    with pytest.raises(error) as info:
        call(lab)
    exc = info.value
    assert isinstance(exc, GranjaxError)
    message = str(exc)
    for word in words:
        assert word in message, (word, message)
    # one readable sentence: no line breaks, no user value echoed at length
    assert "\n" not in message and len(message) < 400, message
    assert engine_calls == []  # no fit, no sample ran
    assert sorted(p.name for p in lab.scene.parent.iterdir()) == before  # nothing written


def test_a_long_user_value_is_cut_in_the_message(lab, engine_calls):
    for call in (_fit(posterior="x" * 5000), _fit(posterior={"y" * 5000: 1}), _fit(fidelity="z" * 5000),
                 lambda lab: Param("\x1b[2J" + "w" * 5000), _profile(lam="v" * 5000)):
        with pytest.raises(ParameterError) as info:
            call(lab)
        message = str(info.value)
        assert len(message) < 400 and "\x1b" not in message and "…" in message, message
    assert engine_calls == []


def test_valid_posterior_options_are_kept():
    from granjax.scene._api import MAX_POSTERIOR_DRAWS, _posterior_options

    assert _posterior_options(None) is None and _posterior_options(False) is None
    assert _posterior_options({}) is None and _posterior_options(True) == {}
    opts = {"num_samples": np.int64(500), "num_warmup": 500, "num_chains": 2, "seed": 3,
            "temperatures": "auto", "cutoff_width": 0.01}
    out = _posterior_options(opts)
    assert out == {**opts, "num_samples": 500} and type(out["num_samples"]) is int
    assert _posterior_options({"temperatures": [1.0, 0.5, 0.25]}) == {"temperatures": (1.0, 0.5, 0.25)}
    assert _posterior_options({"temperatures": 8, "seed": None}) == {"temperatures": 8, "seed": None}
    assert _posterior_options({"num_samples": MAX_POSTERIOR_DRAWS, "cutoff_width": 1}) == {
        "num_samples": MAX_POSTERIOR_DRAWS, "cutoff_width": 1.0}


def test_valid_param_and_profile_arguments_are_accepted():
    import jax.numpy as jnp

    for value in (1, 1.5, np.float32(2.0), np.int64(3), np.array(1.0), jnp.asarray(1.0)):
        assert Param(value, min=0, max=np.float64(10.0), vary=np.bool_(True)).value is value
    prof = couette.profile(np.arange(4), lam=np.float32(2.0), lam_star=1, log_v0=np.int64(0), wall_at=6.0,
                           n_layers=4.0)
    assert prof.log_v.shape == (4,)
    fit = least_squares(_line, {"a": Param(1.0, min=0.0)}, args=(X, Y + 0.01 * np.sin(7 * X)),
                       max_steps=100.0, rtol=1e-10, f_scale=1)
    assert bool(fit.converged) and float(fit.values["a"]) == pytest.approx(2.0, abs=0.05)


def test_errors_are_exported_typed():
    assert issubclass(granjax.ParameterError, ValueError) and issubclass(granjax.OutputError, OSError)
