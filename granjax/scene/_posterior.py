"""``granjax fit SCENE --posterior``: posterior draws of the scene's own model.

The sampler is :func:`granjax.fit.sample` (NUTS with window adaptation, blackjax) on the same
residual function the fit minimised (the driver's :class:`~granjax.scene._driver.Residuals`,
with the error bars the fit used, estimated scales included, and, for incline flow tables, the
cutoff rows), started at the fit's optimum, flat priors inside the parameters' bounds.

The cutoff rows are the one exception to "the same residual function". In the fit they are a
near-hard wall (``w max(0, g + delta)`` with ``w = 1e4``, :mod:`granjax.scene.kinds.incline._model`): the
best fit *within* the region where the law with its cutoff describes every run. A posterior on
that wall is one NUTS cannot integrate: where a constraint binds, every leapfrog step that
crosses it diverges (fits/dem_chute_flows: 2,015 divergent transitions of 4,000, r_hat 1.07).
The posterior therefore gives each constraint a stated width ``s`` in ln h
(:data:`CUTOFF_WIDTH`, ``--posterior-cutoff-width``): the rows become ``max(0, g + delta) / s``,
the likelihood ``exp(-max(0, g)^2 / 2 s^2)`` of "this run flowed, so h_stop(theta) < h, to
within a fraction s of h". The default, 1 % of h, is finer than a layer's thickness is known
(a flowing layer dilates by several % against a stopped one) and makes no visible difference
to the posterior: on fits/dem_chute_flows, quadrature of the posterior at s = 0.001, 0.003 and
0.01 gives means within 0.11 sd of each other for every parameter
(tests/test_posterior_cutoff.py holds the quadrature), while NUTS crosses a wall of that width
without diverging.

The draws go to ``posterior.csv`` in the long form of every figure's data (``panel`` = the
parameter, ``series`` = the chain, ``x`` = the draw, ``y`` = the value, in the parameter's own
unit), which is also exactly what the corner plot ``posterior.png`` draws (a parameter in layers
times the bead diameter, in the scene's length unit, where it has one: the histogram's top axis
gives the layers); the summary (mean, sd, 3 % and 97 % quantiles,
r_hat, bulk and tail ESS, divergences) goes into ``result.json`` under ``posterior``.
"""

from __future__ import annotations

import numpy as np

from .._errors import DataError

__all__ = ["attach_posterior", "mixing_notes"]

#: Chains agree where every parameter's R-hat is below this (the notes, and ``auto``'s switch).
R_HAT_MAX = 1.01

#: The width ``s`` (in ln h) of the cutoff constraints in the posterior (see the module doc).
CUTOFF_WIDTH = 0.01


def mixing_notes(summary, draws, *, r_hat_max=R_HAT_MAX, outside=0.10):
    """Notes on parameters whose chains disagree (``r_hat >= r_hat_max``).

    A chain with more than ``outside`` of its draws beyond the central 99 % of the other chains'
    pooled draws is named: it sits in, or visits, a region the others never reach (another mode
    of the posterior, or a tail crossed rarely), which more draws of the same chains cure only
    slowly. Otherwise the chains have merely mixed slowly, and more draws help."""
    notes = []
    for name, row in summary.items():
        if row["r_hat"] < r_hat_max:
            continue
        d = np.asarray(draws[name], float)
        apart = []
        for c in range(d.shape[0]):
            lo, hi = np.quantile(np.delete(d, c, axis=0), [0.005, 0.995])
            frac = float(np.mean((d[c] < lo) | (d[c] > hi)))
            if frac > outside:
                apart.append(f"chain {c} ({100 * frac:.0f} % of its draws)")
        if apart:
            notes.append(f"posterior: r_hat {row['r_hat']:.3f} for {name}: {', '.join(apart)} outside the "
                         "range of the other chains: another mode, or a tail the chains cross rarely, "
                         "which more draws of the same chains may not cure; read the draws "
                         "(posterior.csv), not only the summary; replica exchange "
                         "(--posterior-temperatures K) weighs separated modes")
        else:
            notes.append(f"posterior: r_hat {row['r_hat']:.3f} for {name}: the chains have not mixed; "
                         "draw more (--posterior-samples)")
    return notes


#: The ladder of ``--posterior-temperatures auto`` when NUTS alone disagrees: 8 replicas,
#: geometric from beta = 1 to 0.01 (see the measurements in the README, "Several modes").
AUTO_TEMPERATURES = 8


def attach_posterior(result, *, num_warmup=1000, num_samples=1000, num_chains=4, seed=0,
                     temperatures="auto", cutoff_width=CUTOFF_WIDTH):
    """Sample the posterior of a result of one fit (a Couette profile, or an incline scene,
    whose tables are fitted jointly); adds ``result.extra["posterior"]``
    (the summary) and ``result.curves["posterior"]`` (the draws, long form).

    ``temperatures``: replicas per chain of :func:`granjax.fit.sample` (``1``: NUTS alone), or
    ``"auto"``: NUTS alone, then, if its chains disagree (R-hat >= 1.01 for a parameter),
    replica exchange with :data:`AUTO_TEMPERATURES` replicas from the same seed, which is what
    the result keeps (and says). ``cutoff_width``: the width s in ln h of the incline cutoff
    constraints (the module doc; > 0, no effect on scenes without them)."""
    import dataclasses
    import math

    from ..fit import Param, sample
    from ..fit._sample import prefetch as prefetch_sampler
    from . import _driver as D
    from ._result import Frame

    o = result.outcome
    if o is None:
        raise DataError("--posterior samples one fit: a Couette scene needs one profile (this one holds "
                        f"{0 if result.profiles is None else len(result.profiles)} profiles)")
    p = o.problem
    if not (isinstance(cutoff_width, (int, float)) and math.isfinite(cutoff_width) and cutoff_width > 0):
        raise DataError(f"the posterior's cutoff width must be a number > 0, got {cutoff_width!r}")
    model, width = p.model, None
    if getattr(model, "cutoff", False) and p.constraints is not None:
        width = float(cutoff_width)
        model = dataclasses.replace(model, penalty_weight=1.0 / width)
    residuals = D.Residuals(model, tuple(b.table for b in p.blocks))
    data = D._data(p, D._sizes([p]), o.sigma)
    params = {k: Param(o.values[k], min=s.min, max=s.max, vary=s.vary) for k, s in p.specs.items()}

    def draw(k):
        post = sample(residuals, params, args=(data,), num_warmup=num_warmup,
                      num_samples=num_samples, num_chains=num_chains, key=seed, temperatures=k,
                      _cached=True)
        # granjax's estimators, not ArviZ's: a scene's result then does not depend on whether
        # arviz is installed (they agree to 1e-10, tests/test_sample.py), and the process does
        # not import it (benchmarks/DESIGN.md, "Imports")
        table = post.summary(diagnostics="granjax")
        return post, {name: {c: float(v) for c, v in row.items()} for name, row in table.iterrows()}

    # the compiled sampler loads from disk on another core while the least-squares refit that
    # starts the chains runs here. Not replica exchange's for "auto": NUTS alone mostly agrees
    # (R-hat < 1.01), and its load (a second of a core for 8 replicas) would then be for nothing
    first = 1 if temperatures == "auto" else temperatures
    prefetch_sampler(residuals, params, args=(data,), num_warmup=num_warmup,
                     num_samples=num_samples, temperatures=first)
    post, summary = draw(first)
    why = None
    if temperatures == "auto":
        worst = max(summary, key=lambda n: summary[n]["r_hat"])
        if summary[worst]["r_hat"] >= R_HAT_MAX:
            why = (f"NUTS alone: r_hat {summary[worst]['r_hat']:.3f} for {worst}; sampled again "
                   f"with replica exchange, {AUTO_TEMPERATURES} replicas per chain")
            post, summary = draw(AUTO_TEMPERATURES)
    exchange = len(post.betas) > 1
    sampler = ("NUTS with window adaptation (blackjax)" + (
        f", replica exchange of {len(post.betas)} tempered replicas per chain" if exchange else "")
        + ", the fit's own Gaussian likelihood, flat priors inside the bounds" + (
            f"; the cutoff constraints as one-sided walls {width:g} wide in ln h" if width else ""))
    from ._result import PosteriorSummary

    result.extra["posterior"] = PosteriorSummary(
        sampler=sampler, num_chains=num_chains, num_warmup=num_warmup, num_samples=num_samples, seed=seed,
        divergences=tuple(int(d) for d in post.divergences), temperatures=tuple(float(b) for b in post.betas),
        cutoff_width=width, swap_acceptance=np.asarray(post.swap_acceptance, float).round(4).tolist(),
        why=why, summary=summary, file="posterior.csv")
    panel, series, x, y = [], [], [], []
    for name, d in post.draws.items():
        d = np.asarray(d, float)
        for c in range(d.shape[0]):
            panel += [name] * d.shape[1]
            series += [f"chain {c}"] * d.shape[1]
            x.append(np.arange(d.shape[1], dtype=float))
            y.append(d[c])
    result.curves["posterior"] = Frame({"panel": np.asarray(panel, dtype=object),
                                        "series": np.asarray(series, dtype=object),
                                        "x": np.concatenate(x), "y": np.concatenate(y),
                                        "y_err": np.full(len(panel), np.nan)})
    if why:
        result.notes.append(f"posterior: {why}")
    result.notes.extend(mixing_notes(summary, post.draws))
    if sum(post.divergences):
        result.notes.append(f"posterior: {int(sum(post.divergences))} divergent transition(s)")
        if width and result.cutoff and result.cutoff.get("active"):
            # the one-sided rows make the likelihood a steep wall where an active constraint
            # binds; a leapfrog step across it diverges when the wall is narrow
            result.notes.append(
                "posterior: the flow rule's cutoff constraints are active, and they enter the "
                f"likelihood as a steep wall (one-sided rows {width:g} wide in ln h): the sampler "
                "cannot integrate across it, so the draws next to the wall are not to be trusted "
                "(result.json cutoff.active: the constraints that bind at the fit; a wider "
                "--posterior-cutoff-width softens the wall)")
    return post
