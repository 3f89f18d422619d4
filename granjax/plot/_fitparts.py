"""Read values, free-parameter names and covariance from any fit-result flavour (duck typing)."""

from __future__ import annotations

import math

import numpy as np


def _num(x):
    try:
        return float(np.asarray(x))
    except (TypeError, ValueError):
        return math.nan


def fit_parts(fit):
    """``(values, free, covariance)`` of a fit result.

    Accepts a :class:`granjax.fit.FitResult` (``values``, ``param_names``, ``covariance``), the
    scene engine's ``FitOut`` (``values``, ``free``, ``covariance``), a dict with those keys, or
    a ``result.json``-style dict (``parameters: {name: {value, stderr, vary}}`` and a
    ``correlation`` dict-of-dicts, from which the covariance is rebuilt). ``covariance`` is over
    ``free`` in that order (NaN-filled where unknown).
    """
    get = (lambda k, d=None: fit.get(k, d)) if isinstance(fit, dict) else (
        lambda k, d=None: getattr(fit, k, d))
    if isinstance(fit, dict) and "parameters" in fit and "values" not in fit:
        params = fit["parameters"]
        values = {k: _num(p["value"]) for k, p in params.items()}
        free = [k for k, p in params.items() if p.get("vary", True)]
        sd = np.array([_num(params[k].get("stderr")) if params[k].get("stderr") is not None
                       else math.nan for k in free])
        corr = fit.get("correlation") or {}
        c = np.array([[_num(corr.get(a, {}).get(b)) if corr.get(a, {}).get(b) is not None
                       else (1.0 if a == b else math.nan) for b in free] for a in free])
        cov = c * np.outer(sd, sd) if free else np.zeros((0, 0))
        return values, free, cov
    values = {k: _num(v) for k, v in dict(get("values")).items()}
    free = get("param_names") or get("free") or list(values)
    free = list(free)
    cov = get("covariance")
    cov = np.full((len(free), len(free)), math.nan) if cov is None else np.asarray(cov, float)
    return values, free, cov


def correlation_of(fit, names=None):
    """``(matrix, names)`` of a fit's correlation (see :func:`fit_parts` for what is accepted).

    Also accepts a square array with ``names``, or a dict-of-dicts ``{a: {b: r}}``.
    """
    if isinstance(fit, np.ndarray) or (isinstance(fit, (list, tuple)) and names is not None):
        m = np.asarray(fit, float)
        names = list(names) if names is not None else [f"p{i}" for i in range(len(m))]
        return m, names
    if isinstance(fit, dict) and fit and all(isinstance(v, dict) for v in fit.values()) \
            and "parameters" not in fit:
        names = list(fit)
        return np.array([[_num(fit[a].get(b)) if fit[a].get(b) is not None else math.nan
                          for b in names] for a in names]), names
    corr = None if isinstance(fit, dict) else getattr(fit, "correlation", None)
    if isinstance(corr, dict):
        return correlation_of(corr)
    _, free, cov = fit_parts(fit)
    if corr is None:
        sd = np.sqrt(np.diag(cov))
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = cov / np.outer(sd, sd)
    return np.asarray(corr, float), free
