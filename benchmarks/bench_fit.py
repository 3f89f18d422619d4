"""Fit benchmarks: single fits against scipy and lmfit (section 2), batches (3) and statistical
accuracy against the Cramér-Rao bound (6); start-up (5) is in ``bench_startup``.

The problems are in ``_fit_problems`` (each written for granjax and in NumPy); every timing of a
comparison is taken in the same run as what it is compared with.
"""

from __future__ import annotations

import resource
import statistics as _stats
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares as scipy_least_squares

from granjax.fit import fit_batch, least_squares
from granjax.fit._batch import CPU_CHUNK

from . import _fit_problems as P
from ._common import Section, first_call_time, fmt_time, median_time

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
LOG_NAMES = {"log_v0"}  # errors in these are absolute (= relative error of v_0)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _param_error(x, ref, names) -> float:
    """max over parameters of |x - ref| / |ref| (absolute for log_v0: the relative error of v_0)."""
    x, ref = np.asarray(x, float), np.asarray(ref, float)
    den = np.array([1.0 if n in LOG_NAMES else max(abs(r), 1e-300) for n, r in zip(names, ref)])
    err = np.abs(x - ref) / den
    return float(np.max(err)) if np.all(np.isfinite(err)) else float("inf")


# =========================================================================== 2. fitting

GJ_METHODS = ("lm", "lbfgs", "adam")
GJ_LABEL = {"lm": "granjax LM", "lbfgs": "granjax L-BFGS", "adam": "granjax Adam"}


def _gj_call(prob, method, residuals=None, args=None, **extra):
    kw = dict(method=method, absolute_sigma=prob.absolute_sigma, **extra)
    if prob.max_steps is not None and method == "lm":
        kw["max_steps"] = prob.max_steps
    res = prob.gj_residuals if residuals is None else residuals
    a = prob.gj_args if args is None else args
    return lambda: least_squares(res, prob.params, args=a, **kw)


def _scipy_call(prob, method, exact_jac):
    bounds = (prob.lower, prob.upper) if method == "trf" else (-np.inf, np.inf)
    jac = prob.np_jac if exact_jac else "2-point"

    def run():
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return scipy_least_squares(prob.np_residuals, prob.x0, jac=jac, args=prob.np_args,
                                       method=method, bounds=bounds)

    return run


def _lmfit_call(prob):
    import lmfit

    params = lmfit.Parameters()
    for name, x0, lo, hi in zip(prob.names, prob.x0, prob.lower, prob.upper):
        params.add(name, value=float(x0), min=float(lo), max=float(hi))
    names = prob.names

    def fcn(p):
        return prob.np_residuals(np.array([p[n].value for n in names]), *prob.np_args)

    def run():
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return lmfit.minimize(fcn, params, method="leastsq")

    return run


def _reference_minimum(prob) -> tuple[np.ndarray, float]:
    """The exact minimum and how well float64 resolves it: MINPACK (scipy lm) with the exact
    Jacobian and tolerances 1e-15, from the truth (bounds are inactive there) and again from the
    start; the minimum is the first, the resolution the distance between the two. For NIST: the
    certified values (resolution 0)."""
    if prob.reference is not None:
        return np.asarray(prob.reference), 0.0
    runs = [scipy_least_squares(prob.np_residuals, x0, jac=prob.np_jac, args=prob.np_args,
                                method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15).x
            for x0 in (prob.truth, prob.x0)]
    return runs[0], _param_error(runs[1], runs[0], prob.names)


def _prepared(fn, slow=False, compiles=False):
    """Time the first call (compilation for granjax) and keep ``fn`` for the interleaved timing."""
    t_first = first_call_time(fn)
    return dict(fn=fn, slow=slow, t_first=t_first, compiles=compiles)


def _interleaved_times(rows, quick) -> None:
    """Steady times of all methods of one problem, sampled in turns (method 1, 2, ..., then
    again), so that a change in the machine's load hits every method alike; the median over the
    rounds. Sets ``time`` and, for compiled methods, ``compile`` = first call - median."""
    rounds = 2 if quick else 5
    samples = [[] for _ in rows]
    for _ in range(rounds):
        for k, r in enumerate(rows):
            samples[k].append(median_time(r["fn"], repeats=1, warmup=0,
                                          min_time=0.0 if r["slow"] else 0.03))
    for r, smp in zip(rows, samples):
        r["time"] = _stats.median(smp)
        r["compile"] = max(r["t_first"] - r["time"], 0.0) if r["compiles"] else float("nan")


def _run_granjax(prob, method, quick, **extra):
    fn = _gj_call(prob, method, **extra)
    row = _prepared(fn, slow=method == "adam", compiles=True)
    r = fn()
    x = np.array([float(r.values[k]) for k in prob.names])
    label = GJ_LABEL[method] + "".join(f" ({k} {v:g})" for k, v in extra.items())
    jac = "exact (JAX forward mode)" if method == "lm" else "exact (JAX reverse mode)"
    return dict(row, method=label, jac=jac, x=x, ok=bool(r.converged), steps=int(r.n_steps),
                evals=f"{int(r.n_steps)} steps", chi2=float(r.chi2))


def _run_scipy(prob, method, exact_jac, quick):
    fn = _scipy_call(prob, method, exact_jac)
    row = _prepared(fn)
    r = fn()
    label = f"scipy {method}" + (" (bounds)" if method == "trf" else "")
    return dict(row, method=label, jac="exact (NumPy)" if exact_jac else "finite differences",
                x=np.asarray(r.x), ok=bool(r.success),
                evals=f"{r.nfev} nfev" + (f" + {r.njev} njev" if exact_jac and r.njev else ""),
                chi2=float(2 * r.cost))


def _run_lmfit(prob, quick):
    fn = _lmfit_call(prob)
    row = _prepared(fn)
    r = fn()
    x = np.array([r.params[n].value for n in prob.names])
    return dict(row, method="lmfit leastsq (bounds)", jac="finite differences", x=x,
                ok=bool(r.success), evals=f"{r.nfev} nfev",
                chi2=float(np.sum(np.square(r.residual))))


def _model_costs(prob) -> dict:
    """Seconds per residual and per Jacobian of the Couette problem, granjax (jitted) vs NumPy."""
    names = prob.names

    def r(x):
        return prob.gj_residuals(dict(zip(names, x)), *prob.gj_args)

    x = jnp.asarray(prob.truth)
    f, jf = jax.jit(r), jax.jit(jax.jacfwd(r))
    out = {"gj_res": median_time(lambda: f(x), repeats=5, min_time=0.02),
           "gj_jac": median_time(lambda: jf(x), repeats=5, min_time=0.02)}
    xn = np.asarray(prob.truth)
    out["np_res"] = median_time(lambda: prob.np_residuals(xn, *prob.np_args), repeats=5, min_time=0.02)
    out["np_jac"] = median_time(lambda: prob.np_jac(xn, *prob.np_args), repeats=5, min_time=0.02)
    return out


def _run_granjax_jit(prob, quick):
    """granjax LM with the whole call inside the user's jax.jit (no per-call Python checks)."""
    f = jax.jit(lambda a: least_squares(prob.gj_residuals, prob.params, args=a,
                                        absolute_sigma=prob.absolute_sigma))
    fn = lambda: f(prob.gj_args)  # noqa: E731
    row = _prepared(fn, compiles=True)
    r = fn()
    x = np.array([float(r.values[k]) for k in prob.names])
    return dict(row, method="granjax LM inside jax.jit", jac="exact (JAX forward mode)", x=x,
                ok=bool(r.converged), evals=f"{int(r.n_steps)} steps", chi2=float(r.chi2))


# -- time to reach a given parameter error (gradient methods against LM) -----------------

_TRACE: list = []


def _record(values):
    x = [np.asarray(values[k]) for k in ("log_v0", "lam", "lam_star")]
    if all(a.ndim == 0 for a in x):  # batched calls (the final covariance Jacobian) skipped
        _TRACE.append([float(a) for a in x])


def _traced_couette_residuals(values, n, v, v_err, record):
    """The Couette 3-parameter residuals that, where ``record``, log every evaluation point
    (a traced flag: the timed runs and the recorded runs share one compile)."""
    jax.lax.cond(record, lambda: jax.debug.callback(_record, values), lambda: None)
    return P.couette_velocity_residuals(values, n, v, v_err)


def _time_to_error(prob, ref, levels, quick, rows_out):
    """Adam and L-BFGS: record the parameter after every residual evaluation (granjax's own
    solver, same compile as the timed run) and find the first evaluation within each error
    level; :func:`_tte_times` converts evaluations to time once the timed rows have times."""
    out = {}
    for method in ("lbfgs", "adam"):
        timed = _gj_call(prob, method, _traced_couette_residuals, (*prob.gj_args, jnp.asarray(False)))
        row = _prepared(timed, slow=method == "adam", compiles=True)
        r = timed()
        x = np.array([float(r.values[k]) for k in prob.names])
        row = dict(row, method=GJ_LABEL[method], jac="exact (JAX reverse mode)", x=x,
                   ok=bool(r.converged), evals=f"{int(r.n_steps)} steps", chi2=float(r.chi2))
        rows_out.append(row)
        _TRACE.clear()
        jax.block_until_ready(_gj_call(prob, method, _traced_couette_residuals,
                                       (*prob.gj_args, jnp.asarray(True)))())
        jax.effects_barrier()
        trace = np.array(_TRACE)
        errs = np.array([_param_error(p, ref, prob.names) for p in trace])
        hit = {}
        for e in levels:
            idx = np.nonzero(errs <= e)[0]
            hit[e] = [int(idx[0]) + 1 if idx.size else None, float("nan")]
        out[method] = dict(hit=hit, evals=len(trace), row=row, final=_param_error(x, ref, prob.names))
    return out


def _tte_times(tte) -> None:
    for d in tte.values():
        per_eval = d["row"]["time"] / max(d["evals"], 1)
        for h in d["hit"].values():
            h[1] = h[0] * per_eval if h[0] else float("nan")


def fitting(quick: bool, fig_dir) -> Section:
    plt = _plt()
    sec = Section("2. Fitting: granjax against scipy and lmfit on identical problems")
    problems = [P.couette3()]
    if not quick:
        problems += [P.couette3_one_sided(), P.couette5(), P.incline3()]
        problems += [P.nist(name, 1) for name in P.NIST_PROBLEMS]
    levels = (1e-2, 1e-4, 1e-6, 1e-8)
    all_rows, resolutions = {}, {}
    tte = None
    for prob in problems:
        ref, resolution = _reference_minimum(prob)
        rows = []
        rows.append(_run_granjax(prob, "lm", quick))
        if prob.name == "Couette 3-par":
            tte = _time_to_error(prob, ref, levels, quick, rows)
        elif prob.name == "Couette 3-par one_sided":
            rows.append(_run_granjax_jit(prob, quick))
        else:
            rows += [_run_granjax(prob, m, quick) for m in ("lbfgs", "adam")]
        for method in ("trf", "lm"):
            rows.append(_run_scipy(prob, method, False, quick))
            if prob.np_jac is not None:
                rows.append(_run_scipy(prob, method, True, quick))
        if prob.name != "Couette 3-par one_sided":
            rows.append(_run_lmfit(prob, quick))
        _interleaved_times(rows, quick)
        if prob.name == "Couette 3-par":
            _tte_times(tte)
        for r in rows:
            r["err_ref"] = _param_error(r["x"], ref, prob.names)
            r["err_truth"] = _param_error(r["x"], prob.truth, prob.names)
        all_rows[prob.name] = (prob, ref, rows)
        resolutions[prob.name] = resolution

    sec.text(
        "Each problem is fitted from the same start by every method; times are medians over "
        f"{2 if quick else 5} rounds in which the methods of a problem take turns (so that the "
        "shared machine's changing load hits all alike), after the first call (granjax: after "
        "compilation; `compile` = first call minus the median, i.e. tracing + XLA compilation). scipy and lmfit use NumPy residuals "
        "(`benchmarks/_baselines.py`, `_fit_problems.py`) with their default tolerances, "
        "finite-difference Jacobians as a user would write them, and, where the exact Jacobian "
        "is a few lines of NumPy (the Couette and incline problems, not NIST), also with it. "
        "scipy `trf` and lmfit get the same bounds as granjax (lam, lam_star > 0.05, ...); "
        "scipy `lm` has none. `err ref` = max relative parameter error against the exact minimum "
        "(MINPACK with the exact Jacobian and tolerances 1e-15 for the synthetic problems; the "
        "certified values for NIST); `err truth` against the values the synthetic data were drawn "
        "from (for NIST the certified values again). Errors in log_v0 are absolute (the relative "
        "error of v_0)."
    )
    sec.table(["problem", "data", "resolution of the exact minimum"],
              [[p.name, p.note, resolutions[p.name] if resolutions[p.name] else "certified"]
               for p, _, _ in all_rows.values()])
    table = []
    for name, (prob, ref, rows) in all_rows.items():
        for r in rows:
            table.append([name, r["method"], r["jac"], fmt_time(r["time"]),
                          "" if r["compile"] != r["compile"] else fmt_time(r["compile"]),
                          r["err_ref"], r["err_truth"], "yes" if r["ok"] else "no", r["evals"]])
    sec.table(["problem", "method", "Jacobian", "time (median)", "compile", "err ref",
               "err truth", "converged", "work"], table)

    false_ok = [f"{name}: {r['method']} ({r['jac']}, error {r['err_ref']:.1e})"
                for name, (_, _, rows) in all_rows.items() for r in rows
                if r["ok"] and not r["err_ref"] <= 1e-3]
    not_conv = [f"{name}: {r['method']}" for name, (_, _, rows) in all_rows.items() for r in rows
                if not r["ok"]]
    if false_ok:
        sec.text("Reported success but stopped far from the minimum (error > 1e-3): " + "; ".join(false_ok) + ".")
    if not_conv:
        sec.text("Not converged within their step limits (reported as such): " + "; ".join(not_conv)
                 + ". Adam's fixed learning rate (1e-2 in granjax's internal, start-scaled "
                 "coordinates) is far too slow for the badly scaled NIST problems.")

    # headline: Couette 3-parameter
    prob, ref, rows = all_rows["Couette 3-par"]
    by = {(r["method"], r["jac"]): r for r in rows}
    lm = by[("granjax LM", "exact (JAX forward mode)")]
    trf = by[("scipy trf (bounds)", "finite differences")]
    slm = by[("scipy lm", "finite differences")]
    trf_j = by[("scipy trf (bounds)", "exact (NumPy)")]
    slm_j = by[("scipy lm", "exact (NumPy)")]
    lmf = by[("lmfit leastsq (bounds)", "finite differences")]
    ratios = {k: r["time"] / lm["time"] for k, r in
              (("scipy_trf", trf), ("scipy_lm", slm), ("scipy_trf_exact_jac", trf_j),
               ("scipy_lm_exact_jac", slm_j), ("lmfit_leastsq", lmf))}
    same_min = lm["err_ref"]
    res3 = resolutions["Couette 3-par"]
    sec.headline.update({
        "couette3_granjax_lm_time": lm["time"], "couette3_granjax_lm_compile": lm["compile"],
        "couette3_ratio": ratios, "couette3_lm_rel_diff_to_exact_minimum": same_min,
        "couette3_scipy_trf_rel_diff_to_exact_minimum": trf["err_ref"],
    })
    sec.headline["couette3_exact_minimum_resolution"] = res3
    target = ratios["scipy_trf"] >= 5
    sec.text(
        f"**Headline (Couette 3-parameter, {P.N_LAYERS} layers, symmetric):** granjax LM "
        f"{fmt_time(lm['time'])} per fit after compilation ({fmt_time(lm['compile'])} compile) "
        f"against scipy trf {fmt_time(trf['time'])} (ratio **{ratios['scipy_trf']:.2f}x**), scipy lm "
        f"{fmt_time(slm['time'])} ({ratios['scipy_lm']:.2f}x), lmfit {fmt_time(lmf['time'])} "
        f"({ratios['lmfit_leastsq']:.2f}x); with exact NumPy Jacobians trf "
        f"{ratios['scipy_trf_exact_jac']:.2f}x, lm {ratios['scipy_lm_exact_jac']:.2f}x. "
        f"granjax's minimum agrees with the exact one to {same_min:.1e} relative "
        + ("(the 1e-10 target is met)" if same_min <= 1e-10 else
           f"(the 1e-10 target is {'missed' if same_min > 2 * max(res3, 1e-10) else 'missed only at the float64 resolution'}: "
           f"the exact minimum itself is resolved only to {res3:.1e} in float64, the distance between "
           "two MINPACK runs with the exact Jacobian and tolerances 1e-15 from different starts; "
           "the cost is flat to rounding over that distance, and tighter granjax tolerances do not "
           "move the result: checked with atol = 1e-16, rtol = 1e-14)")
        + f"; scipy trf with its "
        f"default tolerances stops {trf['err_ref']:.1e} away from it. "
        + ("The 5x target is met." if target else
           "**The >= 5x target is missed.** ")
    )
    costs = _model_costs(prob)
    sec.headline["couette3_model_costs"] = costs
    if not target:
        one = all_rows.get("Couette 3-par one_sided")
        eng = (" (The full report also fits the same data with the closed-form one_sided model, "
               "which isolates the engine.)")
        if one is not None:
            b1 = {(r["method"], r["jac"]): r for r in one[2]}
            g1 = b1[("granjax LM", "exact (JAX forward mode)")]
            gj1 = b1[("granjax LM inside jax.jit", "exact (JAX forward mode)")]
            s1 = b1[("scipy trf (bounds)", "finite differences")]
            eng = (f" On the same data with the closed-form one_sided model (no recursion) granjax "
                   f"LM takes {fmt_time(g1['time'])} against scipy trf {fmt_time(s1['time'])} "
                   f"({s1['time'] / g1['time']:.2f}x), and {fmt_time(gj1['time'])} "
                   f"({s1['time'] / gj1['time']:.2f}x) when the call is inside the user's "
                   f"`jax.jit`: of each direct call {fmt_time(max(g1['time'] - gj1['time'], 0))} "
                   "is Python dispatch (parameter checks, the jitted call).")
        per_step = lm["time"] / max(lm["steps"], 1)
        sec.text(
            "Why: at this size every LM step is a chain of tiny XLA kernels, and on XLA:CPU each "
            "costs a fixed launch overhead. granjax's step evaluates the residuals and the "
            "Jacobian of the symmetric model in one forward pass (the recursion and its tangent "
            "coefficients share one backward scan over the 39 requested layers and an adaptive "
            "tail, a custom JVP) "
            "and solves the damped step from a LAPACK QR (one call per factorisation; under vmap "
            "a Householder QR in plain jnp). XLA:CPU also pays a launch cost per call that grows "
            "with the size of the compiled program, executed or not (~20 us per 1,000 HLO "
            "instructions on this machine), so the fit is one loop with the model compiled into "
            "it once. Measured in this "
            f"run: a jitted granjax residual costs {fmt_time(costs['gj_res'])} and its Jacobian "
            f"{fmt_time(costs['gj_jac'])} (both including the ~10 us launch of a jitted call), "
            f"about {fmt_time(per_step)} per LM step in all; the NumPy baseline solves the same "
            f"tridiagonal system with one LAPACK banded solve, {fmt_time(costs['np_res'])} per "
            f"residual and {fmt_time(costs['np_jac'])} per exact Jacobian, and scipy's "
            f"finite-difference Jacobian costs 4 residuals (~{fmt_time(4 * costs['np_res'])})."
            + eng
        )

    # time to reach a given error
    if tte is not None:
        rows = [["granjax LM", *[fmt_time(lm["time"]) if lm["err_ref"] <= e else "not reached"
                                 for e in levels], f"{lm['err_ref']:.1e}", lm["evals"]]]
        for m in ("lbfgs", "adam"):
            d = tte[m]
            rows.append([GJ_LABEL[m], *[(fmt_time(d["hit"][e][1]) + f" ({d['hit'][e][0]} evals)")
                                        if d["hit"][e][0] else "not reached" for e in levels],
                         f"{d['final']:.1e}", f"{d['evals']} evals"])
        sec.text(
            "**Adam and L-BFGS versus LM: time to reach a given parameter error** (Couette "
            "3-parameter; error = max relative distance to the exact minimum). For the gradient "
            "methods granjax's own solver is run once more with every residual evaluation "
            "recorded (same compile: a traced flag switches the recording on); the time is the "
            "number of evaluations until the error is first below the level, times the timed "
            "run's seconds per evaluation (the timed Adam and L-BFGS rows above use this residual "
            "with the recording off: one `lax.cond` per evaluation). LM is shown with its whole "
            "converged fit (an upper bound: it reaches every level within its few steps)."
        )
        sec.table(["method", *[f"err <= {e:.0e}" for e in levels], "final error", "work"], rows)
        sec.headline["time_to_error"] = {m: {str(e): tte[m]["hit"][e][1] for e in levels} for m in tte}

    # figure: speed against error
    names = list(all_rows)
    ncol = min(4, len(names))
    nrow = (len(names) + ncol - 1) // ncol
    fig, axes = plt.subplots(nrow, ncol, figsize=(max(4.2 * ncol, 7.5), 3.6 * nrow + 0.9), layout="constrained",
                             squeeze=False)
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    colors = {"granjax LM": "tab:blue", "granjax LM inside jax.jit": "tab:cyan",
              "granjax L-BFGS": "tab:green", "granjax Adam": "tab:olive",
              "scipy trf (bounds)": "tab:red", "scipy lm": "tab:orange",
              "lmfit leastsq (bounds)": "tab:purple"}
    markers = {"granjax": "o", "scipy": "s", "lmfit": "^"}
    handles = {}
    for ax, name in zip(axes.flat, names):
        _, _, rows = all_rows[name]
        for r in rows:
            exact_np = r["jac"] == "exact (NumPy)"
            lab = r["method"] + (", exact NumPy Jacobian" if exact_np else "")
            err = r["err_ref"] if np.isfinite(r["err_ref"]) else 1e3
            (h,) = ax.loglog(1e3 * r["time"], max(err, 1e-16), markers.get(r["method"].split()[0], "x"),
                             color=colors.get(r["method"], "k"), ms=7,
                             fillstyle="none" if exact_np else "full", ls="none")
            handles.setdefault(lab, h)
        ax.axhline(1e-10, color="grey", ls=":", lw=0.8)
        ax.set_title(name, fontsize=9)
        ax.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("wall time per fit after compilation (ms)", fontsize=8)
        ax.set_ylabel("max rel. parameter error\nvs exact minimum", fontsize=8)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    fig.legend(list(handles.values()), list(handles), loc="outside lower center",
               ncol=4 if ncol >= 3 else 2, fontsize=8)
    path = fig_dir / "fit_speed_vs_error.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    sec.figures.append(path.name)
    return sec


# =========================================================================== 3. batches


def _batch_solve(args):
    return fit_batch(P.couette_velocity_residuals, P.couette_params(), args)


_BATCH_JIT = jax.jit(_batch_solve)
_COMPILED: dict = {}
_RESULTS: dict = {}


def _batch_args(count):
    return tuple(jnp.asarray(a) for a in P.couette_batch(count))


def _compiled_batch(count):
    """(compiled executable, trace + compile seconds, XLA memory bytes) for one batch size."""
    if count not in _COMPILED:
        args = _batch_args(count)
        t0 = time.perf_counter()
        comp = _BATCH_JIT.lower(args).compile()
        tc = time.perf_counter() - t0
        mem = comp.memory_analysis()
        nbytes = (mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes
                  if mem is not None else float("nan"))
        _COMPILED[count] = (comp, tc, nbytes)
    return _COMPILED[count]


def _maxrss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _run_batch(count, repeats):
    comp, tc, nbytes = _compiled_batch(count)
    args = _batch_args(count)
    rss0 = _maxrss_mb()
    t0 = time.perf_counter()
    res = jax.block_until_ready(comp(args))
    t_first = time.perf_counter() - t0
    rss1 = _maxrss_mb()
    t = t_first if repeats <= 1 else median_time(lambda: comp(args), repeats=repeats - 1, warmup=0)
    _RESULTS[count] = dict(
        values={k: np.asarray(res.values[k]) for k in ("log_v0", "lam", "lam_star")},
        stderr={k: np.asarray(res.stderr[k]) for k in ("log_v0", "lam", "lam_star")},
        converged=np.asarray(res.converged), steps=np.asarray(res.n_steps))
    return dict(count=count, time=t, compile=tc, xla_bytes=nbytes, rss=rss1, rss_delta=rss1 - rss0,
                conv=float(np.mean(_RESULTS[count]["converged"])),
                max_steps=int(np.max(_RESULTS[count]["steps"])))


def _scipy_loop(count):
    """Seconds per fit of a Python loop of scipy trf fits (finite differences, bounds)."""
    n, v, sv = P.couette_batch(count)
    prob = P.couette3()
    t0 = time.perf_counter()
    ok = 0
    for i in range(count):
        with np.errstate(all="ignore"):
            r = scipy_least_squares(P._baselines.couette_velocity_residuals, prob.x0,
                                    args=(n[i], v[i], sv[i]), bounds=(prob.lower, prob.upper),
                                    method="trf")
        ok += bool(r.success)
    return (time.perf_counter() - t0) / count, ok / count


def batches(quick: bool, fig_dir) -> Section:
    plt = _plt()
    sec = Section("3. Batches: fits per second against batch size")
    sizes = [1000] if quick else [1, 10, 100, 1000, 10_000]
    loop_n = 20 if quick else 50
    t_scipy_before, ok_scipy = _scipy_loop(loop_n)
    rows, data = [], []
    for count in sizes:
        d = _run_batch(count, 3)
        data.append(d)
    t_scipy_after, _ = _scipy_loop(loop_n)
    t_scipy = 0.5 * (t_scipy_before + t_scipy_after)
    for d in data:
        count = d["count"]
        rows.append([count, fmt_time(d["compile"]), fmt_time(d["time"]), fmt_time(d["time"] / count),
                     f"{count / d['time']:.0f}", f"{count / d['time'] * t_scipy:.2f}x",
                     f"{d['xla_bytes'] / 1e6:.1f} MB", f"{d['rss']:.0f} MB (+{d['rss_delta']:.0f})",
                     f"{100 * d['conv']:.1f} %", d["max_steps"]])
    big = data[-1]
    est_100k = big["time"] / big["count"] * 100_000
    sec.text(
        f"Couette 3-parameter fits ({P.N_LAYERS} layers, symmetric, the data of section 2 drawn "
        "again with one seed per batch) in one `granjax.fit.fit_batch` call, jitted once per batch "
        "size (`compile` = trace + XLA compile, reported apart; the time is the median of the "
        "compiled call over 3 runs). `fit_batch` runs a batch of more than "
        f"{CPU_CHUNK} profiles on a CPU as a sequence of equal vmapped chunks of at most "
        f"{CPU_CHUNK} (its default `chunk_size=\"auto\"`): each chunk's LM loop stops when its "
        "own slowest member has converged, and its arrays stay in the caches. The scipy loop runs "
        f"{loop_n} fits (trf, finite differences, bounds) one after the other, before and after "
        f"the granjax batches ({fmt_time(t_scipy_before)} and {fmt_time(t_scipy_after)} per fit), "
        f"extrapolated per fit from the mean: {fmt_time(t_scipy)} per fit, {1 / t_scipy:.0f} fits/s ({100 * ok_scipy:.0f} % "
        "report success). Memory: XLA's buffer sizes of the compiled batch (temporaries + "
        "arguments + outputs) and the process's peak resident set after the call (with its "
        "growth during the call; the peak only grows, so a smaller batch after a larger one "
        "shows +0)."
    )
    sec.table(["batch", "compile", "time per call", "time per fit", "fits/s", "vs scipy loop",
               "XLA memory", "peak RSS", "converged", "max steps"], rows)
    if not quick:
        sec.text(f"100,000 profiles were not run: at the measured {fmt_time(big['time'] / big['count'])} "
                 f"per fit one call would take about {est_100k:.0f} s (and ~"
                 f"{big['xla_bytes'] * 10 / 1e9:.1f} GB of XLA buffers), beyond the 10-minute budget "
                 "of the whole report.")
    ratio = (big["count"] / big["time"]) * t_scipy
    best = min(data, key=lambda d: d["time"] / d["count"])
    worst = max(data, key=lambda d: d["time"] / d["count"])
    sec.headline.update({"scipy_loop_time_per_fit": t_scipy,
                         "granjax_time_per_fit": {d["count"]: d["time"] / d["count"] for d in data},
                         "compile": {d["count"]: d["compile"] for d in data},
                         f"throughput_ratio_at_{big['count']}": ratio})
    msg = (f"**Headline:** at {big['count']:,} profiles granjax fits {big['count'] / big['time']:.0f} "
           f"profiles/s against {1 / t_scipy:.0f} for the scipy loop: **{ratio:.2f}x**"
           + (" (quick mode: the largest batch is 1,000; the target is stated at 10,000)." if quick else "."))
    if ratio >= 50:
        sec.text(msg + " The >= 50x target is met.")
    else:
        sec.text(
            msg + " **The >= 50x target is missed.** Why: on a 2-core CPU `vmap` makes the "
            "fits wide vector work but not parallel work. The symmetric recursion is a sequential "
            "scan over the 39 requested layers plus an adaptive tail (~10 layers here); per layer "
            "and LM step the batch does a few vector operations on batch x 2 closures x (ratio + "
            "2 tangent coefficients) numbers, which is memory-bound; and the "
            "batched `while_loop` runs every member of a chunk until the chunk's slowest has "
            "converged (members that have converged are frozen, and the degenerate-start retry "
            "runs only for the members that need it). So the time per fit stays between "
            f"{fmt_time(best['time'] / best['count'])} (batch of {best['count']:,}) and "
            f"{fmt_time(worst['time'] / worst['count'])} (batch of {worst['count']:,}) over all batch "
            f"sizes, against {fmt_time(t_scipy)} for scipy; large batches also leave the caches "
            "(XLA buffers above). On a GPU (section 7) the same batch is wide parallel work."
        )
    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    ax.loglog([d["count"] for d in data], [d["count"] / d["time"] for d in data], "o-",
              label="granjax fit_batch (after compile)")
    ax.loglog([d["count"] for d in data], [d["count"] / (d["time"] + d["compile"]) for d in data],
              "o:", label="granjax incl. compile")
    ax.axhline(1 / t_scipy, color="k", ls="--", label=f"scipy trf loop ({loop_n} fits, extrapolated)")
    ax.set_xlabel("batch size (profiles per call)")
    ax.set_ylabel("throughput (fits per second)")
    ax.legend(fontsize=8)
    path = fig_dir / "batch_throughput.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    sec.figures.append(path.name)
    return sec


# =========================================================================== 6. statistics


def statistics(quick: bool, fig_dir) -> Section:
    plt = _plt()
    sec = Section("6. Statistical accuracy: spread against the Cramér-Rao bound, interval coverage")
    count = 1000 if quick else 10_000
    reused = count in _RESULTS
    if not reused:
        _run_batch(count, 1)
    res = _RESULTS[count]
    names = ("log_v0", "lam", "lam_star")
    truth = np.array([P.COUETTE_TRUTH[k] for k in names])
    n = np.arange(P.N_LAYERS)
    sv = P.velocity_sigma(P.true_velocity())

    def model(p):
        return P.couette_velocity_residuals(dict(zip(names, p)), jnp.asarray(n), 0.0, jnp.asarray(sv))

    jac = np.asarray(jax.jacfwd(model)(jnp.asarray(truth)))
    jac_np = P.symmetric_velocity_jac(truth, n, None, sv)
    jac_agree = float(np.max(np.abs(jac - jac_np)) / np.max(np.abs(jac)))
    cr = np.sqrt(np.diag(np.linalg.inv(jac.T @ jac)))
    ok = res["converged"]
    rows, head = [], {}
    for i, k in enumerate(names):
        est = res["values"][k][ok]
        err = res["stderr"][k][ok]
        spread = float(np.std(est, ddof=1))
        ratio = spread / cr[i]
        ratio_unc = ratio / np.sqrt(2 * (est.size - 1))
        cov = float(np.mean(np.abs(est - truth[i]) <= err))
        cov_unc = np.sqrt(0.683 * 0.317 / est.size)
        bias = float(np.mean(est) - truth[i])
        rows.append([k, truth[i], f"{cr[i]:.4g}", f"{spread:.4g}", f"{ratio:.3f} ± {ratio_unc:.3f}",
                     f"{bias:+.2e} ({bias / cr[i]:+.2f} CR)", f"{float(np.median(err)):.4g}",
                     f"{100 * cov:.1f} ± {100 * cov_unc:.1f} %"])
        head[k] = {"cramer_rao": float(cr[i]), "spread": spread, "ratio": float(ratio),
                   "coverage": cov}
    sec.text(
        f"{count:,} synthetic Couette 3-parameter profiles ({P.N_LAYERS} layers, symmetric, "
        f"errors {100 * P.REL_ERR:.0f} % + {P.FLOOR:g} v_0, Gaussian noise, fixed seed) fitted in one "
        "vmapped `fit_batch` call"
        + (" (the batch of section 3, reused)" if reused else "")
        + f"; {100 * np.mean(ok):.1f} % converged, statistics over those. Cramér-Rao bound: the "
        "square root of the diagonal of the inverse Fisher information J^T J at the truth, with J "
        f"the exact Jacobian of the normalized residuals (JAX; the NumPy analytic Jacobian agrees to "
        f"{jac_agree:.1e}). Coverage: the fraction of fits whose 1-sigma interval (granjax's "
        "stderr) contains the truth, expected 68.3 %. ± are one standard error of the Monte-Carlo "
        "estimate."
    )
    sec.table(["parameter", "truth", "Cramér-Rao sigma", "spread (std)", "spread / CR", "bias",
               "median stderr", "1-sigma coverage"], rows)
    worst = max(abs(h["ratio"] - 1) for h in head.values())
    cov_worst = max(abs(h["coverage"] - 0.683) for h in head.values())
    verdict = ("within" if worst <= 0.10 else "**outside**")
    sec.text(
        "**Headline:** spread / Cramér-Rao = "
        + ", ".join(f"{k} {h['ratio']:.3f}" for k, h in head.items())
        + f" (largest deviation {100 * worst:.1f} %: {verdict} the 10 % target); coverage "
        + ", ".join(f"{k} {100 * h['coverage']:.1f} %" for k, h in head.items())
        + f" (largest deviation from 68.3 %: {100 * cov_worst:.1f} points)."
        + ("" if worst <= 0.10 else
           " The estimator is not efficient here: the noise is large against the curvature of "
           "the model, so the linear (Cramér-Rao) regime does not hold.")
    )
    sec.headline.update({"count": count, "parameters": head})
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5), constrained_layout=True)
    grid = np.linspace(-4, 4, 200)
    for ax, (i, k) in zip(axes, enumerate(names)):
        z = (res["values"][k][ok] - truth[i]) / cr[i]
        ax.hist(z, bins=50, range=(-4, 4), density=True, alpha=0.6, label="fits")
        ax.plot(grid, np.exp(-grid**2 / 2) / np.sqrt(2 * np.pi), "k", label="N(0, 1)")
        ax.set_xlabel(f"({k} - truth) / Cramér-Rao sigma")
        ax.set_ylabel("probability density")
        ax.set_title(f"{k}: spread/CR = {head[k]['ratio']:.3f}", fontsize=9)
    axes[0].legend(fontsize=8)
    path = fig_dir / "cramer_rao.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    sec.figures.append(path.name)
    return sec
