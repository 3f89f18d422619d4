"""A third scene kind through the public contract alone (granjax.scene.SceneKind): an
exponential-decay profile y = A exp(-x / ell) with its own table, fit, candidate models and
figure, handled end to end by `granjax validate/fit/compare`. The fit is checked against
scipy's curve_fit on the same data (an independent reference)."""

import json

import numpy as np
import pytest

from granjax.cli import main
from granjax.scene import Candidate, Frame, SceneKind, TableSpec, register_kind, result_of_fit, unregister_kind

ROW = {"type": "object", "title": "a decaying signal", "required": ["x", "y"],
       "properties": {"x": {"type": "number", "minimum": 0}, "y": {"type": "number"},
                      "y_err": {"type": "number", "exclusiveMinimum": 0}},
       "x-unique": ["x"], "x-min-rows": 3}


def _fit(scene, shape):
    import jax.numpy as jnp

    from granjax.fit import Param, least_squares

    t = scene.tables["signal"]
    x, y, e = (jnp.asarray(t[c]) for c in ("x", "y", "y_err"))
    curve = {"exponential": lambda p: p["A"] * jnp.exp(-x / p["ell"]),
             "linear": lambda p: p["A"] * (1 - x / p["ell"])}[shape]
    start = {"A": Param(float(t["y"].max()), min=0.0), "ell": Param(float(np.ptp(t["x"])) / 2, min=1e-6)}
    return least_squares(lambda p: (y - curve(p)) / e, start), curve


class Decay(SceneKind):
    name = "decay"
    description = "a signal decaying with distance"
    tables = {"signal": TableSpec("decay_signal", "y", "y_err", ("x",), row_schema=ROW)}

    def fit(self, scene, plan, *, options, progress):
        res, curve = _fit(scene, "exponential")
        t = scene.tables["signal"]
        model = np.asarray(curve(res.values))
        frame = Frame({"x": t["x"], "y": t["y"], "y_err": t["y_err"], "model": model, "residual": t["y"] - model})
        return result_of_fit(scene, res, model="y = A exp(-x/ell)", curves={"signal": frame})

    def compare(self, scene, plan, *, options):
        rows = []
        for shape in ("exponential", "linear"):
            r, _ = _fit(scene, shape)
            rows.append(Candidate(data="signal", model=shape, formula=shape, k=r.nfree, n=int(r.ndata),
                                  chi2=float(r.chi2), aic=float(r.aic), bic=float(r.bic),
                                  status="converged" if bool(r.converged) else "not_converged",
                                  converged=bool(r.converged)))
        return rows

    def figures(self, result, curves):
        from granjax.plot import FigureData, Panel

        c = curves["signal"]
        fd = FigureData("decay", "decay", [Panel("signal", "x", "y", yscale="log")])
        fd.add("signal", "data", c["x"], c["y"], c["y_err"])
        fd.add("signal", "fit", c["x"], c["model"], style="line")
        return [fd]


@pytest.fixture
def scene(tmp_path):
    kind = register_kind(Decay())
    rng = np.random.default_rng(7)
    x = np.linspace(0.0, 6.0, 25)
    err = 0.02 + 0.05 * np.exp(-x / 1.7)
    y = 3.0 * np.exp(-x / 1.7) + err * rng.standard_normal(x.size)
    rows = ["x,y,y_err"] + [f"{a:.17g},{b:.17g},{c:.17g}" for a, b, c in zip(x, y, err)]
    order = rng.permutation(len(rows) - 1) + 1  # the file's row order must not matter
    (tmp_path / "signal.csv").write_text("\n".join([rows[0]] + [rows[i] for i in order]) + "\n")
    (tmp_path / "scene.toml").write_text('scene = "decay"\ntitle = "third kind"\n'
                                         '[data.signal]\npath = "signal.csv"\n')
    yield tmp_path / "scene.toml", (x, y, err)
    unregister_kind(kind.name)


@pytest.mark.slow
def test_a_third_kind_validates_fits_and_compares_end_to_end(scene, tmp_path, capsys):
    from scipy.optimize import curve_fit

    from granjax.scene._schemas import validator

    path, (x, y, err) = scene
    assert main(["validate", str(path)]) == 0
    out = tmp_path / "out"
    assert main(["fit", str(path), "--out", str(out), "-q"]) == 0
    res = json.loads((out / "result.json").read_text())
    validator("result").validate(res)
    assert res["scene"] == "decay" and res["statistics"]["status"] == "converged"
    popt, pcov = curve_fit(lambda x, a, ell: a * np.exp(-x / ell), x, y, p0=(2.0, 1.0), sigma=err,
                           absolute_sigma=True)
    for k, name in enumerate(("A", "ell")):
        assert res["parameters"][name]["value"] == pytest.approx(popt[k], rel=1e-6)
        assert res["parameters"][name]["stderr"] == pytest.approx(np.sqrt(pcov[k, k]), rel=1e-4)
    csv = np.genfromtxt(out / "signal.csv", delimiter=",", names=True)
    assert np.all(np.diff(csv["x"]) > 0)  # canonical order, whatever the file's
    fig = np.genfromtxt(out / "decay.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert (out / "decay.png").stat().st_size > 0 and {"data", "fit"} == set(fig["series"])

    capsys.readouterr()
    assert main(["compare", str(path)]) == 0
    text = capsys.readouterr().out
    assert text.index("exponential") < text.index("linear")  # ranked by AIC, best first


def test_a_third_kind_gets_the_shared_input_checks(scene, tmp_path, capsys):
    path, _ = scene
    (tmp_path / "signal.csv").write_text("x,yy\n0,1\n1,0.5\n2,0.2\n")
    assert main(["validate", str(path)]) == 2
    assert "missing required column(s) 'y'" in " ".join(capsys.readouterr().err.split())
    (tmp_path / "scene.toml").write_text('scene = "decay"\n[data.flow]\npath = "signal.csv"\n')
    assert main(["validate", str(path)]) == 2
    assert "a decay scene has no table 'flow'" in " ".join(capsys.readouterr().err.split())
