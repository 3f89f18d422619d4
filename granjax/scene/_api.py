"""Public entry points: fit_scene, simulate_scene, compare_scene, validate_scene."""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping, Sequence

import numpy as np

from .._errors import DataError, ParameterError
from .._text import safe
from ._kind import Candidate, scene_kind
from ._load import Scene, did_you_mean, load_scene

__all__ = ["fit_scene", "simulate_scene", "compare_scene", "validate_scene", "load_scene"]

#: The Couette fidelities ``fit_scene(fidelity=...)`` accepts (``"auto"``: fit each, choose by
#: AIC); ``simulate_scene`` takes the first three. ``None``: the scene's own.
FIDELITY_CHOICES = ("one_sided", "symmetric", "coupled", "auto")

#: The most draws, and the most warmup steps, per chain that ``fit_scene(posterior=...)``
#: accepts: a guard against a typo (a million is hours of sampling and gigabytes of draws for a
#: scene's model; the default is 1000).
MAX_POSTERIOR_DRAWS = 1_000_000

#: The most chains ``fit_scene(posterior=...)`` accepts (default 4; the chains run in threads).
MAX_POSTERIOR_CHAINS = 1000

#: The most tempered replicas per chain ``posterior={"temperatures": K}`` accepts (``"auto"``
#: switches to 8).
MAX_POSTERIOR_REPLICAS = 64

#: The widest cutoff constraint, in ln h, ``posterior={"cutoff_width": s}`` accepts. The width
#: ``s`` is the scale of ``max(0, ln h_stop(theta) - ln h) / s``: at ``s = 1`` a run that flowed
#: may already have h_stop up to e = 2.7 times its own thickness at one standard deviation, so a
#: wider one no longer constrains the law's cutoff at all (the default is 0.01, 1 % of h; see
#: :mod:`granjax.scene._posterior`).
MAX_CUTOFF_WIDTH = 1.0

#: The options of ``fit_scene(posterior={...})`` (those of
#: :func:`granjax.scene._posterior.attach_posterior`).
POSTERIOR_OPTIONS = ("num_warmup", "num_samples", "num_chains", "seed", "temperatures", "cutoff_width")

#: ``seed`` is a JAX PRNG seed: a signed 64-bit integer.
_SEED_RANGE = (-(2**63), 2**63 - 1)


def _shown(value) -> str:
    """A short, safe description of a user's value for a message (never a long value verbatim)."""
    if isinstance(value, str):
        return f"the string {safe(repr(value), 40)}"
    if value is None or isinstance(value, (bool, numbers.Number)):
        return safe(repr(value), 40)
    shape = getattr(value, "shape", None)
    if shape is not None and tuple(shape) == ():
        return safe(repr(value), 40)
    return f"a {safe(type(value).__name__, 40)}"


def _is_bool(value) -> bool:
    return isinstance(value, (bool, np.bool_))


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not _is_bool(value)


def _check_fidelity(where, fidelity, choices):
    if fidelity is not None and not (isinstance(fidelity, str) and fidelity in choices):
        raise ParameterError(f"{where}: fidelity must be None (the scene's) or one of "
                             f"{', '.join(map(repr, choices))}, got {_shown(fidelity)}.")


def _check_progress(where, progress):
    if progress is not None and not _is_bool(progress):
        raise ParameterError(f"{where}: progress must be True, False or None (bars only on a "
                             f"terminal), got {_shown(progress)}.")


def _posterior_options(posterior) -> dict | None:
    """The checked options of ``fit_scene(posterior=...)`` for ``attach_posterior``, or None
    for no posterior (None, False or an empty dict, as before). ParameterError, before any fit,
    names the bad key or value and what is accepted."""
    listed = ", ".join(POSTERIOR_OPTIONS)
    if posterior is None or _is_bool(posterior):
        return {} if posterior else None
    if not isinstance(posterior, Mapping):
        raise ParameterError(f"fit_scene: posterior must be True, None or a dict of options ({listed}), "
                             f"got {_shown(posterior)}.")
    if not posterior:
        return None
    out = {}
    for key, value in posterior.items():
        if key not in POSTERIOR_OPTIONS:
            hint = did_you_mean(key, POSTERIOR_OPTIONS) if isinstance(key, str) else ""
            raise ParameterError(f"fit_scene: unknown posterior option {safe(repr(key), 40)}{hint}; "
                                 f"the options are {listed}.")
        out[key] = _posterior_value(key, value)
    return out


def _posterior_value(key, value):
    where = f"fit_scene: posterior option {key}"
    if key in ("num_warmup", "num_samples", "num_chains"):
        top = MAX_POSTERIOR_CHAINS if key == "num_chains" else MAX_POSTERIOR_DRAWS
        if not (_is_int(value) and 1 <= value <= top):
            raise ParameterError(f"{where} must be a whole number from 1 to {top:,}, got {_shown(value)}.")
        return int(value)
    if key == "seed":
        lo, hi = _SEED_RANGE
        if value is not None and not (_is_int(value) and lo <= value <= hi):
            raise ParameterError(f"{where} must be None or a whole number (a signed 64-bit integer), "
                                 f"got {_shown(value)}.")
        return None if value is None else int(value)
    if key == "temperatures":
        return _temperatures(where, value)
    # cutoff_width
    real = isinstance(value, numbers.Real) and not _is_bool(value)
    if not (real and math.isfinite(value) and 0 < value <= MAX_CUTOFF_WIDTH):
        raise ParameterError(f"{where} must be a number > 0 and <= {MAX_CUTOFF_WIDTH:g} (a width in ln h; "
                             f"default 0.01), got {_shown(value)}.")
    return float(value)


def _temperatures(where, value):
    """``"auto"``, a number of replicas, or a ladder of inverse temperatures (1 first)."""
    top = MAX_POSTERIOR_REPLICAS
    if isinstance(value, str) and value == "auto":
        return value
    if _is_int(value):
        if not 1 <= value <= top:
            raise ParameterError(f"{where} must be 'auto' or a whole number of replicas from 1 to {top}, "
                                 f"got {_shown(value)}.")
        return int(value)
    ladder = None
    if (isinstance(value, Sequence) and not isinstance(value, (str, bytes))) or hasattr(value, "__array__"):
        try:
            ladder = tuple(float(b) for b in value)
        except (TypeError, ValueError):
            ladder = None
    if ladder is None:
        raise ParameterError(f"{where} must be 'auto', a whole number of replicas from 1 to {top}, or a "
                             f"list of inverse temperatures, got {_shown(value)}.")
    if not (1 <= len(ladder) <= top and ladder[0] == 1.0 and all(0 < b <= 1 for b in ladder)
            and all(b < a for a, b in zip(ladder, ladder[1:]))):
        raise ParameterError(f"{where}: a list of inverse temperatures must start at 1 and decrease "
                             f"strictly within (0, 1], at most {top} of them, got {safe(ladder, 120)}.")
    return ladder


def _options(scene):
    from ._driver import FitOptions

    o = scene.options
    return FitOptions(loss=o.get("loss", "linear"), max_steps=o.get("max_steps"))


#: seconds between two progress lines where stderr is not a terminal (a pipeline, a log file)
PROGRESS_LINE_S = 5.0


def _progress_lines(desc, total):
    """``update(n | None)`` printing one line to stderr at most every :data:`PROGRESS_LINE_S`
    seconds (fits done of the total, the fidelity in ``desc``, seconds elapsed), and a last one
    when the work took longer than that: progress for a log, where a bar would be noise."""
    import sys
    import threading
    import time

    start = time.monotonic()
    state = {"done": 0, "last": start}
    lock = threading.Lock()

    def say(now, word):
        print(f"granjax: {word} {desc}: {state['done']} of {total} fits, {now - start:.0f} s",
              file=sys.stderr, flush=True)

    def update(n):
        now = time.monotonic()
        with lock:
            if n is None:
                if now - start >= PROGRESS_LINE_S:
                    say(now, "fitted")
                return
            state["done"] += n
            if now - state["last"] >= PROGRESS_LINE_S:
                state["last"] = now
                say(now, "fitting")

    return update


def _progress(progress):
    """A factory ``(desc, total) -> update(n | None)`` of progress reports on stderr, or None.

    ``progress``: None shows a tqdm bar where stderr is a terminal and a line every few seconds
    where it is not (:func:`_progress_lines`); True always a bar; False nothing."""
    import sys

    if progress is False:
        return None
    if progress is None and not sys.stderr.isatty():
        return _progress_lines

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


def _kind(sc, where, fidelity=None):
    """The scene's kind (:mod:`granjax.scene._kind`), with ``fidelity`` checked against it."""
    kind = scene_kind(sc.kind)
    if fidelity is not None and fidelity not in kind.fidelities:
        raise ParameterError(f"{where}: fidelity {fidelity!r} is not one of a {sc.kind} scene "
                             + (f"({', '.join(map(repr, kind.fidelities))})" if kind.fidelities
                                else "(it has one model: give fidelity=None)"))
    return kind


def _plan(sc, fidelity=None):
    return scene_kind(sc.kind).plan(sc, fidelity)


def validate_scene(scene, data=None, *, base_dir=None) -> Scene:
    """Check a scene and its tables (schemas, limits, units, parameters) without fitting;
    returns the checked :class:`~granjax.scene.Scene`. Imports no JAX."""
    sc = load_scene(scene, data, base_dir=base_dir)
    _plan(sc)
    return sc


def fit_scene(scene, data=None, *, fidelity=None, progress=None, base_dir=None, posterior=None,
              scale_errors=None):
    """Fit a scene: a TOML path or a dict (tables may be given as pandas DataFrames in ``data``).

    Returns the :class:`~granjax.scene.SceneResult` that ``granjax fit`` writes as result.json;
    its ``status`` says whether the fit converged (``converged``, ``at_bound``,
    ``not_converged``, ``no_solution``). Bad input raises :class:`~granjax.DataError` (the CLI's
    exit code 2). ``fidelity`` overrides the scene's (Couette); ``progress``: tqdm bars for
    multi-profile tables (None: only on a terminal). ``posterior``: True, or a dict of
    :func:`granjax.fit.sample`'s ``num_warmup``, ``num_samples``, ``num_chains``, ``seed`` and
    ``temperatures`` (or ``"auto"``), and ``cutoff_width`` (incline cutoff constraints), also
    samples the posterior of the fitted model (:mod:`granjax.scene._posterior`); counts are
    whole numbers from 1 to :data:`MAX_POSTERIOR_DRAWS` (:data:`MAX_POSTERIOR_CHAINS` chains,
    :data:`MAX_POSTERIOR_REPLICAS` replicas), ``cutoff_width`` in (0, :data:`MAX_CUTOFF_WIDTH`].
    ``scale_errors``: True or False overrides the scene's ``[options] scale_errors`` (error
    columns only weight the points; their common scale is estimated from the scatter).
    A wrong ``fidelity``, ``progress``, ``posterior`` or ``scale_errors`` raises
    :class:`~granjax.ParameterError` before anything is loaded or fitted.
    """
    _check_fidelity("fit_scene", fidelity, FIDELITY_CHOICES)
    if scale_errors is not None and not isinstance(scale_errors, bool):
        raise ParameterError(f"fit_scene: scale_errors must be True, False or None, got {safe(repr(scale_errors), 80)}")
    _check_progress("fit_scene", progress)
    post = _posterior_options(posterior)
    sc = load_scene(scene, data, base_dir=base_dir)
    if scale_errors is not None:
        sc = dataclasses.replace(sc, options={**sc.options, "scale_errors": scale_errors})
    opts = _options(sc)
    kind = _kind(sc, "fit_scene", fidelity)
    p = kind.plan(sc, fidelity)
    if post is not None:
        kind.check_posterior(sc, p)
    res = kind.fit(sc, p, options=opts, progress=_progress(progress))
    if sc.raw.get("plot", {}).get("x") is not None:  # checked against the tables by load_scene
        res = dataclasses.replace(res, options=dataclasses.replace(res.options, plot_x=sc.raw["plot"]["x"]))
    if post is not None:
        from ._posterior import attach_posterior

        attach_posterior(res, **post)
    return res


def simulate_scene(scene, data=None, *, fidelity=None, base_dir=None):
    """Model curves for the scene's parameter values (no fit), at the data's positions;
    ``fidelity`` (Couette): ``"one_sided"``, ``"symmetric"``, ``"coupled"`` or None (the
    scene's; ``auto`` there means ``one_sided``)."""
    _check_fidelity("simulate_scene", fidelity, FIDELITY_CHOICES[:3])
    sc = load_scene(scene, data, base_dir=base_dir)
    kind = _kind(sc, "simulate_scene", fidelity)
    return kind.simulate(sc, kind.plan(sc, fidelity), fidelity)


def compare_scene(scene, data=None, *, base_dir=None, progress=None):
    """Rank the scene's candidate models by AIC (lowest first); returns a
    :class:`~granjax.scene.Frame` (``.to_pandas()`` for a DataFrame).

    Couette: every fidelity of the scene model, and a pure exponential and a Gaussian centred on
    the wall, all on the velocity table with the same error bars. Incline: the three xi
    families on the flow/h_stop/h_start tables; for profile tables the Bagnold profile against a
    linear one. AIC = -2 ln L + 2k (see :class:`~granjax.scene.Statistics`); ``delta_aic`` is
    relative to the best model of the same data.
    """
    _check_progress("compare_scene", progress)
    sc = load_scene(scene, data, base_dir=base_dir)
    opts = _options(sc)
    kind = scene_kind(sc.kind)
    return _rank([Candidate.of(r) for r in kind.compare(sc, kind.plan(sc), options=opts)])


def _rank(rows):
    import numpy as np

    from ._result import Frame

    groups = {}
    for r in rows:
        groups.setdefault(r.data, []).append(dataclasses.asdict(r))
    out = []
    for data, rs in groups.items():
        finite = [r["aic"] for r in rs if r["aic"] is not None and np.isfinite(r["aic"])]
        best_aic = min(finite) if finite else np.nan
        finite_b = [r["bic"] for r in rs if r["bic"] is not None and np.isfinite(r["bic"])]
        best_bic = min(finite_b) if finite_b else np.nan
        rs = sorted(rs, key=lambda r: (r["aic"] is None or not np.isfinite(r["aic"]), r["aic"] or 0.0))
        for k, r in enumerate(rs, 1):
            r["rank"] = k
            r["delta_aic"] = (r["aic"] - best_aic) if r["aic"] is not None else np.nan
            r["delta_bic"] = (r["bic"] - best_bic) if r["bic"] is not None else np.nan
            out.append(r)
    cols = ["data", "rank", "model", "formula", "k", "n", "chi2", "aic", "delta_aic", "bic", "delta_bic",
            "status", "converged", "parameters"]
    return Frame({c: np.asarray([r.get(c) for r in out], dtype=object) for c in cols})
