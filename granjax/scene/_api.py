"""Public entry points: fit_scene, simulate_scene, compare_scene, validate_scene."""

from __future__ import annotations

from ._load import Scene, load_scene

__all__ = ["fit_scene", "simulate_scene", "compare_scene", "validate_scene", "load_scene"]


def _options(scene):
    from ._driver import FitOptions

    o = scene.options
    return FitOptions(loss=o.get("loss", "linear"), max_steps=o.get("max_steps"))


def _progress(progress):
    """A factory ``(desc, total) -> update(n | None)`` of tqdm bars on stderr, or None.

    ``progress``: None shows bars only when stderr is a terminal; True always; False never."""
    import sys

    if progress is False or (progress is None and not sys.stderr.isatty()):
        return None

    def make(desc, total):
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc=f"fitting {desc}", unit="fit", leave=False, file=sys.stderr)

        def update(n):
            if n is None:
                bar.close()
            else:
                bar.update(n)

        return update

    return make


def _plan(sc, fidelity=None):
    if sc.kind == "couette":
        from . import _couette

        return _couette.plan(sc, fidelity)
    from . import _incline

    return _incline.plan(sc)


def validate_scene(scene, data=None, *, base_dir=None) -> Scene:
    """Check a scene and its tables (schemas, limits, units, parameters) without fitting;
    returns the checked :class:`~granjax.scene.Scene`. Imports no JAX."""
    sc = load_scene(scene, data, base_dir=base_dir)
    _plan(sc)
    return sc


def fit_scene(scene, data=None, *, fidelity=None, progress=None, base_dir=None, posterior=None):
    """Fit a scene: a TOML path or a dict (tables may be given as pandas DataFrames in ``data``).

    Returns the :class:`~granjax.scene.SceneResult` that ``granjax fit`` writes as result.json;
    its ``status`` says whether the fit converged (``converged``, ``at_bound``,
    ``not_converged``, ``no_solution``). Bad input raises :class:`~granjax.DataError` (the CLI's
    exit code 2). ``fidelity`` overrides the scene's (Couette); ``progress``: tqdm bars for
    multi-profile tables (None: only on a terminal). ``posterior``: True, or a dict of
    :func:`granjax.fit.sample`'s ``num_warmup``, ``num_samples``, ``num_chains``, ``seed`` and
    ``temperatures`` (or ``"auto"``), and ``cutoff_width`` (incline cutoff constraints), also
    samples the posterior of the fitted model (:mod:`granjax.scene._posterior`).
    """
    sc = load_scene(scene, data, base_dir=base_dir)
    opts = _options(sc)
    if sc.kind == "couette":
        from . import _couette

        p = _couette.plan(sc, fidelity)
        fits, choices = _couette.fit(sc, p, opts, _progress(progress))
        res = _couette.result(sc, p, fits, choices, opts)
    else:
        from . import _incline

        p = _incline.plan(sc)
        res = _incline.fit(sc, p, opts, _progress(progress))
    if posterior:
        from ._posterior import attach_posterior

        attach_posterior(res, **({} if posterior is True else dict(posterior)))
    return res


def simulate_scene(scene, data=None, *, fidelity=None, base_dir=None):
    """Model curves for the scene's parameter values (no fit), at the data's positions."""
    sc = load_scene(scene, data, base_dir=base_dir)
    if sc.kind == "couette":
        from . import _couette

        return _couette.simulate(sc, _couette.plan(sc, fidelity), fidelity)
    from . import _incline

    return _incline.simulate(sc, _incline.plan(sc))


def compare_scene(scene, data=None, *, base_dir=None, progress=None):
    """Rank the scene's candidate models by AIC (lowest first); returns a
    :class:`~granjax.scene.Frame` (``.to_pandas()`` for a DataFrame).

    Couette: every fidelity of the scene model, and a pure exponential and a Gaussian centred on
    the wall, all on the velocity table with the same error bars. Incline: the three xi
    families on the flow/h_stop/h_start tables; for profile tables the Bagnold profile against a
    linear one. AIC = -2 ln L + 2k (see :class:`~granjax.scene.Statistics`); ``delta_aic`` is
    relative to the best model of the same data.
    """
    sc = load_scene(scene, data, base_dir=base_dir)
    opts = _options(sc)
    if sc.kind == "couette":
        from . import _couette

        rows = _couette.compare(sc, _couette.plan(sc), opts)
    else:
        from . import _incline

        rows = _incline.compare(sc, _incline.plan(sc), opts)
    return _rank(rows)


def _rank(rows):
    import numpy as np

    from ._result import Frame

    groups = {}
    for r in rows:
        groups.setdefault(r["data"], []).append(r)
    out = []
    for data, rs in groups.items():
        finite = [r["aic"] for r in rs if r["aic"] is not None and np.isfinite(r["aic"])]
        best_aic = min(finite) if finite else np.nan
        finite_b = [r["bic"] for r in rs if r["bic"] is not None and np.isfinite(r["bic"])]
        best_bic = min(finite_b) if finite_b else np.nan
        rs = sorted(rs, key=lambda r: (r["aic"] is None or not np.isfinite(r["aic"]), r["aic"] or 0.0))
        for k, r in enumerate(rs, 1):
            r = dict(r)
            r["rank"] = k
            r["delta_aic"] = (r["aic"] - best_aic) if r["aic"] is not None else np.nan
            r["delta_bic"] = (r["bic"] - best_bic) if r["bic"] is not None else np.nan
            out.append(r)
    cols = ["data", "rank", "model", "formula", "k", "n", "chi2", "aic", "delta_aic", "bic", "delta_bic",
            "status", "converged", "parameters"]
    return Frame({c: np.asarray([r.get(c) for r in out], dtype=object) for c in cols})
