r"""The paper's own prediction, tested: do the velocity and the density profile share lambda?

The free-volume profile :math:`\phi_n = e^{-n/\lambda}` (phisol) sets both the density profile
((delta), (delphi)) and the velocity profile ((velsol), through :math:`c_n = s e^{-n/\lambda}`),
so one ``lam`` should describe both (docs/physics.md §1). The test fits the joint scene twice at
the chosen fidelity, with one ``lam`` (``lam_link = "shared"``, the paper) and with ``lam_v`` and
``lam_rho`` (``"separate"``), and forms the likelihood-ratio statistic

.. math:: T = 2(\ln L_\mathrm{sep} - \ln L_\mathrm{shared}) \ge 0

(the same Gaussian likelihood as the fits' AIC: chi-square where the error bars are known,
``n ln(chi2/n)`` per table whose error scale is estimated). Where the regularity conditions hold
(no parameter on or next to a bound), T is chi-square with one degree of freedom under the shared
hypothesis (Wilks): ``p = erfc(sqrt(T/2))``. Where a parameter sits on a bound or next to one
(the density amplitude ``a`` at 0, ``lam`` at its maximum), Wilks' theorem does not apply and a
**parametric bootstrap** is used: ``n_bootstrap`` data sets are drawn from the shared fit (a
table with known errors: Gaussian with those errors; a table whose error scale is estimated: the
wild bootstrap, the separate fit's residuals with random signs, :func:`_resampled`), both models are
refitted to each in one vmapped batch, and ``p = (1 + #{T* >= T}) / (n_bootstrap + 1)`` with its Monte-Carlo error
``sqrt(p (1 - p) / n_bootstrap)``.

Where an error scale is estimated from the scatter (a table without an error column, as in
the bundled DEM scenes, or ``scale_errors = true``), T is not chi-square(1) in samples of this
size: the scales' own noise inflates it (an audit found a mean of 1.19 and a size of 8.2 % at a
nominal 5 % with ~40 points). The bootstrap is then used too (its draws estimate their scales
again, so its law includes that noise; its wild draws keep the data's own noise level at each
point, which the error rule only approximates), and ``method`` says why. Every test also reports the
F-type p-value ``p_value_f``: ``F = (exp(T/n) - 1) (n - k)`` against ``F(1, n - k)``, with ``n``
the points and ``k`` the separate model's free parameters plus the estimated scales less one
(``dof_f = n - k``; exact for one estimated scale and a model linear in its parameters; with
``shared_lambda_bootstrap = 0`` it is the estimated-scale path's p-value), and the bootstrap's
effective degrees of freedom ``effective_dof``, the mean of T* (1 where chi-square(1) holds).

The test needs a density profile: where the separate fit's amplitude ``a`` is less than
:data:`DETECTION` standard errors above 0 (or at its bound), the density table does not identify
``lam_rho``, and the result says ``testable: false`` with a verdict that says why (the p-value is
still reported, but it is no evidence either way).

The profile likelihood of ``lam_rho`` at the separate fit's ``lam_v`` (every other parameter
refitted at each point) shows the tension; the shared hypothesis is ``lam_rho = lam_v``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["shared_lambda_test", "rejects", "bootstrap_draws", "bootstrap_statistics", "N_BOOTSTRAP", "LEVEL", "DETECTION"]

N_BOOTSTRAP = 200
LEVEL = 0.05  # the verdict's level (the p-value is always reported)
_NEAR = 1e-3  # relative distance to a bound that counts as "next to" it
#: the density amplitude ``a`` must be this many standard errors above 0 for the test to mean
#: anything (below it the density table shows no free-volume profile; ``testable`` is false)
DETECTION = 2.0
_SEED = 20_000  # the bootstrap's draws are reproducible
_SHORT_STEPS, _FULL_STEPS = 100, 2000  # the bootstrap's passes and its budget (see _fit_draws)
_SETTLED = 1e-9  # a draw whose -2 ln L moves less than this (relative) over a pass is done (_settled)
#: the upper quantiles of chi-square with one degree of freedom: (Phi^-1(1 - level/2))^2
_CHI2_1 = {0.05: 3.841458820694124, 0.01: 6.6348966010212145}


def rejects(p: float, level: float = LEVEL) -> bool:
    """Whether a test with p-value ``p`` rejects at ``level``: ``p <= level``, the Monte-Carlo
    test's rule (Davison and Hinkley 1997, section 4.2.1). With the bootstrap's
    p = (1 + #{T* >= T}) / (B + 1) it rejects a true null with probability exactly ``level``
    where ``level (B + 1)`` is whole (99 draws at 0.05), at most ``level`` otherwise (the default
    200 draws: 10/201); ``p < level`` would lose one draw's worth of size (4 % with 99 draws).
    The chi-square and F p-values are continuous: there the two rules agree."""
    return bool(p <= level)


def bootstrap_draws(scene) -> int:
    """The scene's ``[options] shared_lambda_bootstrap`` (default :data:`N_BOOTSTRAP`; 0: the
    chi-square p-value only, also where a parameter is on a bound, which the verdict then says)."""
    return int(scene.options.get("shared_lambda_bootstrap", N_BOOTSTRAP))


def _separate_specs(specs: dict, d, tables, given):
    from .kinds.couette._model import default_parameters
    from ._spec import merge_parameters

    defaults = default_parameters(d, tables, "separate")
    user = {}
    for k, v in given.items():
        if k == "lam":  # a start or bounds given for the shared lam apply to both
            user["lam_v"], user["lam_rho"] = v, v
        else:
            user[k] = v
    out = merge_parameters(defaults, user, "<shared-lambda test>", context="separate link")
    shared = {k: s.value for k, s in specs.items()}
    return out, shared


def _near_bound(outcome) -> list:
    names = []
    for k, s in outcome.problem.specs.items():
        if not s.vary:
            continue
        v = outcome.values[k]
        if "at bound" in outcome.reasons.get(k, ""):
            names.append(k)
            continue
        for b in (s.min, s.max):
            if b is not None and abs(v - b) <= _NEAR * max(abs(b), abs(v), 1.0):
                names.append(k)
    return sorted(set(names))


def _with_values(specs, values):
    return {k: s.with_value(values[k]) for k, s in specs.items()}


def _resampled(problem, outcome, rng, tables=None, noise=None):
    """The problem with every block's values drawn from the fit ``outcome`` (the shared model).

    A block with known errors: model + sigma * N(0, 1). A block whose error scale is estimated
    (the error rule, or ``scale_errors``): a **wild bootstrap** draw, model + r_i e_i, with r_i
    the residuals of the fit ``noise`` (default ``outcome``; the test passes the separate
    model's fit), each over 1 - its leverage (:func:`_leverage_corrected`), and e_i = +1 or -1
    at random (Rademacher).

    Why wild: the rule's weights only approximate how the noise varies along the profile, and a
    Gaussian draw with the rule's sigmas tests against the rule's noise, not the data's.
    Rademacher signs keep each point's own noise level, so the draws' law is right whatever
    that shape (Davidson and Flachaire 2008, J. Econometrics 146, 162). On velocity noise
    5 % |v| + 1e-4 (a sum, where the rule adds in quadrature) the Gaussian draws rejected a true
    shared lambda 8.0 +/- 1.6 % of the time at 5 %. Why the separate fit's residuals: they are
    the noise under either hypothesis, where the shared fit's also hold its misfit when the
    lambdas differ, which makes the draws' T* as large as the data's (power 27 +/- 4 % at
    lam_v = 3, lam_rho = 5, against 89 % for the F-type test; 100 scenes, 99 draws each).
    docs/validation.md §1 has the tables.

    A block whose errors came from the error rule (no error column; ``tables``: the scene's
    tables by name) gets the rule applied to the drawn values again, as the fit applied it to
    the data: its weights are then as noisy in the draws as in the data. (With the weights of
    the data held fixed the bootstrap's statistic was narrower than the test's: 10.7 +/- 1.8 %
    rejections at a nominal 5 %.)"""
    from ._kind import table_spec
    from ._spec import rule_sigmas

    noise = outcome if noise is None else noise
    blocks = []
    for b in problem.blocks:
        pred = outcome.pred(b.table)
        if b.estimated:
            y = pred + _leverage_corrected(noise, b) * rng.choice(np.array([-1.0, 1.0]), size=b.n)
        else:
            y = pred + outcome.sigma[b.table] * rng.standard_normal(b.n)
        t = (tables or {}).get(b.table)
        if b.estimated and t is not None and table_spec(t.kind).error not in t.columns:
            sig, rule = rule_sigmas(t.kind, y, {k: v for k, v in b.x.items() if k in ("n", "z")},
                                    np.zeros(b.n, dtype=int), t.error_model)
            blocks.append(dataclasses.replace(b, y=y, sigma=sig, rule=rule))
        else:
            blocks.append(dataclasses.replace(b, y=y))
    return dataclasses.replace(problem, blocks=tuple(blocks))


def _leverage_corrected(fit, block) -> np.ndarray:
    """The fit's residuals of ``block`` divided by 1 - h_i, h_i the leverage of point i (HC3,
    the jackknife's; MacKinnon and White 1985): a fitted point's residual is smaller than its
    noise, most where a few points fix a parameter. HC3, not HC2's sqrt(1 - h_i): with HC2 the
    test rejected a true shared lambda 10.0 +/- 1.5 % of the time at 5 % (400 simulated
    scenes, 39 draws each, rejecting at p < alpha), with HC3 1.8 +/- 0.7 % (and 4.3 +/- 0.6 % with
    99 draws and the Monte-Carlo test's rule p <= alpha, 1,200 scenes, docs/validation.md §1). h_i = (sd of the model at i /
    sigma_i)^2, the delta-method band of the fit over its errors used: both carry the same
    error scale, so h_i is the diagonal of J (J^T J)^-1 J^T of the weighted Jacobian J. Capped
    at 0.99 (a point that fixes a parameter alone)."""
    model, band = (np.asarray(a, float) for a in fit.quantities.pred[block.table])
    h = np.clip((band[:block.n] / fit.sigma[block.table]) ** 2, 0.0, 0.99)
    h = np.where(np.isfinite(h), h, 0.0)
    return (block.y - model[:block.n]) / (1.0 - h)


def bootstrap_statistics(shared, sep, sep_problem, sep_specs, start, n_bootstrap, opts=None, seed=_SEED,
                         tables=None):
    """T* of ``n_bootstrap`` data sets drawn from the shared fit ``shared`` (model + sigma_used
    times N(0, 1), every table): both models refitted to each draw in one batch each, the shared
    one from its fit, the separate one from its fit ``sep`` and from ``start``. NaN where a draw
    gave no finite likelihood. ``tables``: the scene's tables (:func:`_resampled`)."""
    from . import _driver as D

    rng = np.random.default_rng(seed)
    sh_prob = shared.problem
    draws_sh, draws_sep = [], []
    for _ in range(n_bootstrap):
        sh_b = _resampled(sh_prob, shared, rng, tables, noise=sep)
        draws_sh.append(dataclasses.replace(sh_b, starts=(_with_values(sh_prob.specs, shared.values),)))
        draws_sep.append(dataclasses.replace(sep_problem, blocks=sh_b.blocks,
                                             starts=(_with_values(sep_specs, sep.values),
                                                     _with_values(sep_specs, start))))
    opts = opts or D.FitOptions()
    out_sh = _fit_draws(draws_sh, opts)
    out_sep = _fit_draws(draws_sep, opts)
    return np.array([max(a.m2loglike - b.m2loglike, 0.0) for a, b in zip(out_sh, out_sep)])


def _fit_draws(draws, opts):
    """Fit the bootstrap draws with a short step budget, then go on, from where they stopped,
    with only the draws that did not converge in it (in groups of the small batch size), until
    each has converged or settled (its -2 ln L no longer moves, :func:`_settled`) or the full
    budget is spent.

    Why: most draws converge in tens of steps, but a few crawl towards a bound (``lam`` at its
    maximum) for a thousand; in one batch those few hold every member's loop (a vmapped loop
    runs until its slowest member ends; benchmarks/DESIGN.md, "Bootstrap passes"). One
    compiled program (the short one) serves every pass. A continued draw starts from its last
    values and estimates its tables' error scales again (``fit_many``), so it
    ends at the same fixed point (values converged at the scales their own residuals give) as
    a draw that converged in the first pass."""
    from . import _driver as D

    budget = opts.max_steps or _FULL_STEPS
    short = _short(opts)
    out = D.fit_many(draws, short)
    spent = short.max_steps
    slow = [i for i, o in enumerate(out) if not o.engine_converged]
    while slow and spent < budget:
        before = {i: out[i].m2loglike for i in slow}
        for g in range(0, len(slow), D.SMALL_CHUNK):
            group = slow[g:g + D.SMALL_CHUNK]
            # from where it stopped: its last values and its weights as far as they were refined
            again = [dataclasses.replace(out[i].problem, starts=(_with_values(draws[i].specs, out[i].values),))
                     for i in group]
            for i, o in zip(group, D.fit_many(again, short)):
                out[i] = o
        spent += short.max_steps
        slow = [i for i in slow if not out[i].engine_converged and not _settled(before[i], out[i].m2loglike)]
    return out


def _short(opts):
    """The options of the bootstrap's passes (see :func:`_fit_draws`)."""
    return dataclasses.replace(opts, max_steps=min(_SHORT_STEPS, opts.max_steps or _FULL_STEPS))


def _settled(before: float, after: float) -> bool:
    """A draw whose -2 ln L moved by at most :data:`_SETTLED` (relative) over a whole pass is
    done: the bootstrap needs its T*, not its parameters.

    Such draws crawl along a direction the likelihood does not see (lam at its bound with a at
    0, where lam_rho has no effect) until the full budget is spent; their T* is known to
    :data:`_SETTLED` relative, which no p-value can see (benchmarks/DESIGN.md, "Settled
    bootstrap draws")."""
    return math.isfinite(before) and math.isfinite(after) and (
        abs(after - before) <= _SETTLED * max(1.0, abs(before), abs(after)))


def shared_lambda_test(scene, plan, fits, fid, opts, *, n_bootstrap=N_BOOTSTRAP, profile_points=21,
                       method=None):
    """``(test, profile_frame)``: the likelihood-ratio test of one shared lambda (see the module
    docstring) for a single-profile joint Couette scene, and the profile likelihood of lam_rho.

    ``method``: None (chi-square where the error bars are known and the regularity conditions
    hold; the bootstrap where a parameter is on or next to a bound or an error scale is
    estimated; with ``n_bootstrap = 0`` there the F-type test for estimated scales, else
    chi-square), ``"chi2"``, ``"f"`` or ``"bootstrap"`` (``p_value_chi2`` and ``p_value_f`` are
    always reported)."""
    from . import _driver as D
    from .kinds.couette._model import _problems, starts

    shared = fits[fid][0]
    d = plan.datas[0]
    sep_specs, _ = _separate_specs(shared.problem.specs, d, plan.tables, scene.parameters)
    lam = shared.values["lam"]
    start = {**{k: v for k, v in shared.values.items() if k != "lam"}, "lam_v": lam, "lam_rho": lam}
    hints = sep_specs  # the data's own starts for the density parameters
    sep_specs = _with_values(sep_specs, start)
    sep_plan = dataclasses.replace(plan, lam_link="separate", specs=(sep_specs,))
    prob = _problems(scene, sep_plan, fid)[0]
    grid = [sep_specs] + [dict(sep_specs, lam_rho=sep_specs["lam_rho"].with_value(lam * f)) for f in (0.25, 4.0)]
    # where the shared fit flattened the density (a = 0) neither a nor lam_rho has a gradient
    # there: start the density part also from the data's hints, over a range of lam_rho
    grid += [dict(sep_specs, a=hints["a"], rho_cp=hints["rho_cp"], lam_rho=sep_specs["lam_rho"].with_value(lr))
             for lr in (0.5, 1.0, 2.0, 5.0, 20.0)]
    if method not in (None, "chi2", "f", "bootstrap"):
        raise ValueError(f"method must be None, 'chi2', 'f' or 'bootstrap', got {method!r}")
    estimated = sorted(b.table for b in shared.problem.blocks if b.estimated)
    # the programs this test calls load in the background while the separate fit runs; of the
    # bootstrap's two, the separate model's first: it is needed second, but takes the longer to
    # load
    D.prefetch([prob], opts)
    if n_bootstrap > 0 and (method == "bootstrap" or (method is None and (_near_bound(shared) or estimated))):
        D.prefetch([prob], _short(opts), members=2 * n_bootstrap)
        D.prefetch([shared.problem], _short(opts), members=n_bootstrap)
    D.prefetch([_profile_problem(scene, sep_plan, sep_specs, fid)], opts)
    sep = D.fit_one(prob, opts, starts=grid + starts(sep_specs)[1:])
    stat = max(shared.m2loglike - sep.m2loglike, 0.0)
    p_chi2 = math.erfc(math.sqrt(stat / 2.0))
    boundary = sorted(set(_near_bound(shared)) | set(_near_bound(sep)))
    n_points = int(sep.n_points)
    dof_f = n_points - int(sep.n_free) - max(len(estimated) - 1, 0)
    p_f = _f_type_p_value(stat, n_points, dof_f)
    test = {"statistic": stat, "p_value_chi2": p_chi2, "p_value_f": p_f, "dof_f": dof_f,
            "scales_estimated": estimated, "method": "chi2", "n_bootstrap": 0,
            "fidelity": fid, "lam_shared": {"value": lam, "stderr": shared.stderr.get("lam")},
            "lam_v": {"value": sep.values["lam_v"], "stderr": sep.stderr.get("lam_v")},
            "lam_rho": {"value": sep.values["lam_rho"], "stderr": sep.stderr.get("lam_rho")},
            "separate": {"status": sep.status, "chi2": sep.chi2, "aic": sep.aic},
            "parameters_at_bounds": boundary}
    if n_bootstrap > 0 and (method == "bootstrap" or (method is None and (boundary or estimated))):
        t_star = bootstrap_statistics(shared, sep, prob, sep_specs, start, n_bootstrap, opts, tables=scene.tables)
        ok = np.isfinite(t_star)
        b = int(ok.sum())
        p = (1.0 + float(np.sum(t_star[ok] >= stat))) / (b + 1.0)
        test.update({"method": "bootstrap", "n_bootstrap": b, "p_value": p,
                     "mc_error": math.sqrt(p * (1 - p) / max(b, 1)),
                     "effective_dof": float(np.mean(t_star[ok])) if b else None,
                     "bootstrap_statistic_quantiles": {q: float(np.quantile(t_star[ok], q)) for q in (0.5, 0.9, 0.99)}
                     if b else {},
                     # the chi-square test's actual size on these data: the share of draws from the
                     # shared model that it would reject at each level (chi2(1) quantiles 3.841, 6.635)
                     "chi2_size": {level: float(np.mean(t_star[ok] > _CHI2_1[level])) if b else None
                                   for level in _CHI2_1}})
    elif method == "f" or (method is None and estimated and not boundary):
        test.update({"method": "f", "p_value": p_f})
    else:
        test["p_value"] = p_chi2
    p = test["p_value"]
    why = "; ".join(([f"{', '.join(boundary)} on or next to a bound"] if boundary else [])
                    + ([f"error scale of {', '.join(estimated)} estimated"] if estimated else []))
    if test["method"] == "bootstrap":
        how = (f"parametric bootstrap, {test['n_bootstrap']} draws, Monte-Carlo error {test['mc_error']:.2g}"
               + (f"; {why}" if why else ""))
    elif test["method"] == "f":
        how = (f"F-type test, F(1, {dof_f}), for the estimated error scale of {', '.join(estimated)}"
               + (" (no bootstrap: shared_lambda_bootstrap = 0)" if n_bootstrap == 0 else ""))
    else:
        how = "chi-square, 1 degree of freedom" + (
            f"; {why}, where the chi-square law need not hold (no bootstrap: shared_lambda_bootstrap = 0)"
            if why else "")
    lv, lr = test["lam_v"], test["lam_rho"]
    # a consistent with 0: the density table shows no free-volume profile, so it prefers no
    # lam_rho and the likelihood ratio is near 0 whatever the velocity says; a "do not reject"
    # would be no evidence. Detected: a at least DETECTION standard errors above 0.
    a, a_err = sep.values["a"], sep.stderr.get("a")
    a_min = sep.problem.specs["a"].min or 0.0
    if a <= a_min + _NEAR * max(1.0, abs(a_min)):
        test["testable"] = False  # no density drop at all
    elif a_err is not None and math.isfinite(a_err) and a_err > 0:
        test["testable"] = bool(a >= DETECTION * a_err)
    else:  # a held at its upper bound: the largest density drop the model allows
        test["testable"] = True
    verdict = "reject" if rejects(p) else "do not reject"
    numbers = (f"2 ln(L_sep/L_shared) = {stat:.4g}, p = {p:.3g} ({how}); separately lam_v = "
               f"{lv['value']:.4g}, lam_rho = {lr['value']:.4g}")
    if test["testable"]:
        test["verdict"] = (f"the data {verdict} one lambda shared by velocity and density at the {LEVEL:g} "
                           f"level: {numbers}")
    else:
        a_text = f"a = {a:.3g}" + (f" +/- {a_err:.2g}" if a_err is not None and math.isfinite(a_err) else
                                   " at its bound")
        test["verdict"] = ("not testable on these data: the density table shows no free-volume profile "
                           f"({a_text} in the separate fit, less than {DETECTION:g} standard errors from 0), "
                           f"so lam_rho is not identified and the p-value is no evidence for a shared "
                           f"lambda; {numbers}")
    profile = _profile(scene, sep_plan, sep, fid, opts, profile_points)
    from ._result import SharedLambdaTest

    test.update(scales_estimated=tuple(estimated), parameters_at_bounds=tuple(boundary))
    return SharedLambdaTest(**test), profile


def _f_type_p_value(stat: float, n: int, dof: int) -> float | None:
    """``P(F(1, dof) >= (exp(T/n) - 1) dof)``: for one estimated scale ``T = n ln(RSS_0/RSS_1)``,
    so this is the classical F test of the nested models. ``F(1, d)`` is ``t_d^2``:
    ``P = I_{d/(d+F)}(d/2, 1/2)`` (the small tail directly, not as 1 - I)."""
    from ..fit._stats import _betainc

    if dof < 1 or not math.isfinite(stat):
        return None
    f = math.expm1(stat / n) * dof
    return _betainc(dof / 2.0, 0.5, dof / (dof + f)) if f > 0 else 1.0


def _profile(scene, sep_plan, sep, fid, opts, points):
    """-2 ln L of the separate model with lam_v at its best fit and lam_rho held on a grid."""
    from . import _driver as D
    from .kinds.couette._model import LAYER_BOUNDS
    from ._result import Frame

    lo, hi = LAYER_BOUNDS
    lr, lv = sep.values["lam_rho"], sep.values["lam_v"]
    err = sep.stderr.get("lam_rho")
    span = 4 * err if err is not None and math.isfinite(err) and err > 0 else 0.5 * lr
    vals = np.linspace(max(lo, lr - span), min(hi, lr + span), points)
    vals = np.unique(np.clip(np.concatenate([vals, [lv]]), lo, hi))
    prob = _profile_problem(scene, sep_plan, _with_values(sep.problem.specs, sep.values), fid)
    held = prob.specs
    rows = []
    for v in vals:
        st = dict(held, lam_rho=held["lam_rho"].with_value(v))
        o = D.fit_one(dataclasses.replace(prob, specs=st), opts, starts=[st])
        rows.append(o.m2loglike)
    m2 = np.asarray(rows) - sep.m2loglike
    return Frame({"lam_rho": vals, "delta_m2lnL": m2, "lam_v": np.full(len(vals), lv)})


def _profile_problem(scene, sep_plan, specs, fid):
    """The separate model with ``lam_v`` and ``lam_rho`` held at their values in ``specs``."""
    from .kinds.couette._model import _problems

    held = {k: dataclasses.replace(s, vary=k not in ("lam_v", "lam_rho")) for k, s in specs.items()}
    return _problems(scene, dataclasses.replace(sep_plan, specs=(held,)), fid)[0]
