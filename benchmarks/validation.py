"""The validation report: Monte-Carlo tables behind granjax's statistical claims (docs/validation.md).

    python -m benchmarks.validation            # every study, the sizes of docs/validation.md
    python -m benchmarks.validation --quick    # small sizes (a smoke run, minutes)
    python -m benchmarks.validation --only gof coverage

Data are drawn from the models themselves with known parameters (numpy's generator, fixed
seeds), fitted through granjax's public entry points (``fit_scene``, ``least_squares``), and
compared with the truth or with laws from scipy.stats (independent of granjax's own). Every rate
carries its binomial error ``sqrt(p (1 - p) / K)`` and every table says how many scenes it
simulated. The studies' results are also kept in docs/validation.json, so one study can be
rerun (``--only``) and the report rebuilt from the others.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

import granjax
from granjax import couette

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"

# The Couette scenes of the studies: 20 layers next to the wall, one-sided model (velsol),
# velocity errors 5 % + 1e-4 (v_0 = 1), density errors 0.004 around rho_cp = 0.6
N = np.arange(20)
TRUTH = {"log_v0": 0.0, "lam": 4.0, "lam_star": 1.2, "a": 0.3, "rho_cp": 0.6}
V_REL, V_FLOOR, RHO_SIGMA = 0.05, 1e-4, 0.004


def _velocity(lam_star=TRUTH["lam_star"], lam=TRUTH["lam"]):
    return np.exp(np.asarray(couette.profile(N, lam=lam, lam_star=lam_star, fidelity="one_sided").log_v))


def _rate(hits: np.ndarray) -> tuple[float, float]:
    k = max(int(hits.size), 1)
    p = float(np.mean(hits)) if hits.size else math.nan
    return p, math.sqrt(p * (1 - p) / k) if hits.size else math.nan


def _pct(hits) -> str:
    p, e = _rate(np.asarray(hits, bool))
    return f"{100 * p:.1f} ± {100 * e:.1f} %"


# --------------------------------------------------------------------------------------------
# 1. the shared-lambda test: size on every path, power


def _velocity_sigma(v, shape: str = "sum"):
    """The velocity noise's sigma. ``shape``: "sum", 5 % |v| + 1e-4 (the error rule adds the two
    in quadrature, so its weights have not quite the noise's shape), or "quadrature",
    sqrt((5 % v)^2 + 1e-4^2) (the rule's own shape)."""
    return V_REL * v + V_FLOOR if shape == "sum" else np.hypot(V_REL * v, V_FLOOR)


def _joint(rng, lam_v, lam_rho, errors: bool, shape: str = "sum"):
    """One joint scene's tables, velocity noise of ``shape`` (:func:`_velocity_sigma`)."""
    v = _velocity(lam=lam_v)
    ve = _velocity_sigma(v, shape)
    rho = TRUTH["rho_cp"] * (1 - TRUTH["a"] * np.exp(-N / lam_rho))
    vel = pd.DataFrame({"n": N, "v": v + ve * rng.normal(size=N.size)})
    den = pd.DataFrame({"n": N, "rho": rho + RHO_SIGMA * rng.normal(size=N.size)})
    if errors:
        vel["v_err"] = ve
        den["rho_err"] = RHO_SIGMA
    return {"velocity": vel, "density": den}


def _shared_lambda_runs(count, seed, *, lam_v, lam_rho, errors, n_bootstrap, progress, shape="sum"):
    scene = {"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}, "density": {}},
             "options": {"shared_lambda_bootstrap": n_bootstrap}}
    rng = np.random.default_rng(seed)
    rows = []
    t0 = time.perf_counter()
    for i in range(count):
        res = granjax.fit_scene(scene, data=_joint(rng, lam_v, lam_rho, errors, shape), progress=False)
        t = res.tests.get("shared_lambda")
        if t is None or not t["testable"]:
            rows.append(None)
            continue
        rows.append({"T": t["statistic"], "chi2": t["p_value_chi2"], "f": t["p_value_f"],
                     "p": t["p_value"], "method": t["method"], "bounds": bool(t["parameters_at_bounds"]),
                     "dof_f": t["dof_f"]})
        if progress and (i + 1) % 100 == 0:
            print(f"  shared lambda: {i + 1}/{count} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return rows


def study_shared_lambda(quick: bool, progress=True, cases=None) -> dict:
    k = 100 if quick else 2000
    kb = 20 if quick else 1200
    table = {
        "estimated scales, shared (size)": dict(lam_v=4.0, lam_rho=4.0, errors=False, n_bootstrap=0, count=k),
        "estimated scales, shared, bootstrap (size)": dict(lam_v=4.0, lam_rho=4.0, errors=False,
                                                           n_bootstrap=99, count=kb),
        "estimated scales, noise in the rule's shape, shared (size)": dict(
            lam_v=4.0, lam_rho=4.0, errors=False, n_bootstrap=0, count=k, shape="quadrature"),
        "given errors, shared (size)": dict(lam_v=4.0, lam_rho=4.0, errors=True, n_bootstrap=0, count=k),
        "estimated scales, lam_v = 3, lam_rho = 5 (power)": dict(lam_v=3.0, lam_rho=5.0, errors=False,
                                                                n_bootstrap=0, count=k // 4),
        "estimated scales, lam_v = 3, lam_rho = 5, bootstrap (power)": dict(lam_v=3.0, lam_rho=5.0, errors=False,
                                                                            n_bootstrap=99, count=kb // 3),
    }
    out = {}
    for j, (name, c) in enumerate(table.items()):
        if cases and not any(w in name for w in cases):
            continue
        count = c.pop("count")
        t0 = time.perf_counter()
        rows = [r for r in _shared_lambda_runs(count, 100 + j, progress=progress, **c) if r is not None]
        out[name] = {"rows": rows, "simulated": count, "seconds": time.perf_counter() - t0}
    return out


def section_shared_lambda(data: dict) -> list[str]:
    lines = ["## 1. The shared-lambda test: size on each path, and power", "",
             "Joint velocity + density profiles (20 layers, one-sided model, truth lam = 4, lam_star = 1.2, "
             "a = 0.3, rho_cp = 0.6; velocity noise 5 % |v| + 1e-4, density noise 0.004, Gaussian), fitted by "
             "`granjax.fit_scene` (fidelity one_sided). *Estimated scales*: the tables have no error "
             "columns, so each table's error scale is estimated from the scatter (the bundled DEM scenes' "
             "path); *given errors*: `v_err`/`rho_err` columns with the true sigmas. Rejection rates at "
             "alpha = 0.05 and 0.01 of each p-value granjax reports (chi-square(1), the F-type test, the "
             "parametric bootstrap with 99 draws: wild draws, the separate fit's residuals over 1 - their "
             "leverage with random signs, for a table whose scale is estimated), with binomial errors; "
             "mean T is 1 where chi-square(1) "
             "holds. A test rejects where its p-value is <= alpha (the verdict's rule): with 99 draws the "
             "bootstrap's p-value (1 + #{T* >= T}) / 100 is <= 0.05 where at most 4 draws reach T, which a "
             "true null gives with probability exactly 5 % (the Monte-Carlo test's exact level; with the "
             "default 200 draws 10/201 = 4.98 %); at 1 %: no draw reaches T. The error rule adds its relative part and its floor in quadrature, the "
             "simulated noise adds them: the rule's weights have not quite the noise's shape, as with real "
             "data; the row *noise in the rule's shape* draws the noise as sqrt((0.05 v)^2 + 1e-4^2), where "
             "the F-type test is exact up to the model's curvature. Scenes where the test was not testable "
             "(a density fit at a = 0) are left out.", ""]
    lines += ["| case | scenes (testable) | default method | mean T | chi2 5 % | chi2 1 % | F 5 % | F 1 % | "
              "bootstrap 5 % | bootstrap 1 % |", "|" + "---|" * 10]
    for name, d in data.items():
        rows = d["rows"]
        if not rows:
            continue
        T = np.array([r["T"] for r in rows])
        ch = np.array([r["chi2"] for r in rows])
        f = np.array([r["f"] for r in rows])
        boot = [r["p"] for r in rows if r["method"] == "bootstrap"]
        methods = sorted({r["method"] for r in rows})
        mean_t = f"{T.mean():.3f} ± {T.std(ddof=1) / math.sqrt(T.size):.3f}"
        cells = [name, f"{d['simulated']} ({len(rows)})", ", ".join(methods), mean_t,
                 _pct(ch <= 0.05), _pct(ch <= 0.01), _pct(f <= 0.05), _pct(f <= 0.01),
                 _pct(np.array(boot) <= 0.05) if boot else "n/a", _pct(np.array(boot) <= 0.01) if boot else "n/a"]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    shared = data.get("estimated scales, shared (size)")
    if shared and shared["rows"]:
        f = np.array([r["f"] for r in shared["rows"]])
        ch = np.array([r["chi2"] for r in shared["rows"]])
        lines.append(f"Uniformity of the p-values under the null (estimated scales, {f.size} scenes): "
                     f"Kolmogorov-Smirnov p = {stats.kstest(ch, 'uniform').pvalue:.3g} (chi-square(1)), "
                     f"{stats.kstest(f, 'uniform').pvalue:.3g} (F-type, dof {shared['rows'][0]['dof_f']}).")
        lines.append("")
    return lines


# --------------------------------------------------------------------------------------------
# 2. goodness of fit with misstated error bars; 3. interval coverage


def _velocity_batch(rng, count, *, err_factor=None, lam_star=TRUTH["lam_star"], shape="sum"):
    """A table of ``count`` velocity profiles (column profile_id); ``err_factor``: a v_err column
    of ``err_factor`` x the true sigma, or None for no error column (scale estimated); ``shape``
    of the noise as in :func:`_velocity_sigma`."""
    v = _velocity(lam_star=lam_star)
    ve = _velocity_sigma(v, shape)
    frames = []
    for i in range(count):
        f = pd.DataFrame({"profile_id": f"p{i:05d}", "n": N, "v": v + ve * rng.normal(size=N.size)})
        if err_factor is not None:
            f["v_err"] = err_factor * ve
        frames.append(f)
    return pd.concat(frames, ignore_index=True)


def _estimates(profiles, names) -> dict:
    """The converged profiles' values and error bars of ``names`` (profiles.csv columns)."""
    ok = np.asarray(profiles["converged"], bool)
    return {k: {"value": np.asarray(profiles[k], float)[ok].tolist(),
                "stderr": np.asarray(profiles[k + "_err"], float)[ok].tolist()} for k in names}


def _batch_fit(table, **options):
    scene = {"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}}}
    if options:
        scene["options"] = options
    return granjax.fit_scene(scene, data={"velocity": table}, progress=False)


def study_gof(quick: bool, progress=True) -> dict:
    count = 200 if quick else 2000
    out = {}
    for j, factor in enumerate((1.0, 0.5, 2.0)):
        res = _batch_fit(_velocity_batch(np.random.default_rng(200 + j), count, err_factor=factor))
        pr = res.profiles
        ok = np.asarray(pr["converged"], bool)
        out[str(factor)] = {"gof_p": np.asarray(pr["gof_p_value"], float)[ok].tolist(),
                            "redchi": np.asarray(pr["redchi"], float)[ok].tolist(),
                            "dof": int(np.median(np.asarray(pr["dof"])[ok])), "simulated": count}
        if progress:
            print(f"  gof: error factor {factor} done", flush=True)
    return out


def section_gof(data: dict) -> list[str]:
    lines = ["## 2. Goodness of fit: a note exactly when chi2/dof is implausible", "",
             "Tables of single velocity profiles (20 layers, one-sided model, noise 5 % + 1e-4) with a "
             "`v_err` column of 1, 0.5 or 2 times the true sigma, fitted as one multi-profile table by "
             "`granjax.fit_scene`; each profile's `gof_p_value` = P(chi2_dof >= chi2) (profiles.csv). A "
             "goodness-of-fit note is given when either tail probability is below 0.001, so with right "
             "error bars it appears in 0.2 % of fits.", "",
             "| v_err / true sigma | profiles | median dof | mean chi2/dof | note: chi2 too large | "
             "note: chi2 too small |", "|---|---|---|---|---|---|"]
    for factor, d in data.items():
        p = np.asarray(d["gof_p"])
        lines.append(f"| {factor} | {p.size} of {d['simulated']} | {d['dof']} | {np.mean(d['redchi']):.3f} | "
                     f"{_pct(p < 1e-3)} | {_pct(p > 1 - 1e-3)} |")
    lines.append("")
    return lines


DROPS = {"depth_half": math.log(2.0), "depth_e": 1.0, "depth_percent": math.log(100.0)}


def _exact_depth(lam, lam_star, drop):
    """The one-sided profile's exact depth of a fall by ``drop`` in ln v (quadratic formula)."""
    b = 1.0 / lam_star + 0.5 / lam
    return lam * (-b + math.sqrt(b * b + 2.0 * drop / lam))


def study_coverage(quick: bool, progress=True) -> dict:
    count = 300 if quick else 3000
    out = {}
    cases = (("given errors", 1.0, "sum"), ("estimated scale", None, "sum"),
             ("estimated scale, noise in the rule's shape", None, "quadrature"))
    for j, (name, factor, shape) in enumerate(cases):
        res = _batch_fit(_velocity_batch(np.random.default_rng(300 + j), count, err_factor=factor, shape=shape))
        pr = res.profiles
        ok = np.asarray(pr["converged"], bool)
        out[name] = {"simulated": count, "dof": np.asarray(pr["dof"], int)[ok].tolist(),
                     **_estimates(pr, ("log_v0", "lam_star", "depth_half", "depth_e", "depth_percent"))}
        if progress:
            print(f"  coverage: {name} done", flush=True)
    return out


def section_coverage(data: dict) -> list[str]:
    from granjax.fit._stats import quantile, sigma_level

    lines = ["## 3. Coverage of the 68 % and 95 % intervals", "",
             "Single velocity profiles (20 layers, one-sided velocity model: log_v0, lam, lam_star; noise "
             "5 % |v| + 1e-4) fitted as one multi-profile table. *Given errors*: a `v_err` column with the "
             "true sigmas (normal quantiles apply); *estimated scale*: no error column, the error rule's "
             "weights (refined from each fit: the rule on the model's values, the floor from the residuals "
             "where it dominates) and their common scale estimated from each profile's own scatter; *noise "
             "in the rule's shape*: the noise drawn as sqrt((0.05 v)^2 + 1e-4^2), the shape the rule assumes "
             "(the other rows add the two parts, as in §1). Coverage of "
             "value +- q stderr with q the normal quantile and with granjax's quantile (Student-t with the "
             "fit's dof where the scale is estimated, `ci68`/`ci95` in result.json).", "",
             "The depths' truth is the exact crossing of the generating one-sided profile (the positive root "
             "of n/lam_* + n(n+1)/(2 lam) = ln 2, 1, ln 100); mean pull = mean (estimate - truth) / stderr "
             "(0 where unbiased; its error is the standard error of the mean).", "",
             "| errors | quantity | profiles | mean pull | normal 68 % | normal 95 % | granjax 68 % | granjax 95 % |",
             "|---|---|---|---|---|---|---|---|"]
    truth = {"log_v0": TRUTH["log_v0"], "lam_star": TRUTH["lam_star"],
             **{k: _exact_depth(TRUTH["lam"], TRUTH["lam_star"], drop) for k, drop in DROPS.items()}}
    for name, d in data.items():
        dof = np.asarray(d["dof"])
        for k, t in truth.items():
            if k not in d:
                continue
            v, s = np.asarray(d[k]["value"]), np.asarray(d[k]["stderr"])
            z = np.abs(v - t) / s
            pull = (v - t) / s
            cells = [name, k, f"{v.size} of {d['simulated']}", f"{np.mean(pull):+.3f} ± {np.std(pull, ddof=1) / math.sqrt(v.size):.3f}",
                     _pct(z <= 1.0), _pct(z <= 1.959963984540054)]
            for level in (sigma_level(1.0), 0.95):
                q = np.array([quantile(level, None if name == "given errors" else int(n)) for n in dof])
                cells.append(_pct(z <= q))
            lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    return lines


# --------------------------------------------------------------------------------------------
# 4. derivatives through a fit next to a bound


def study_gradients(quick: bool, progress=True) -> dict:
    import jax
    import jax.numpy as jnp

    from granjax.fit import Param, least_squares

    sigma = 0.02
    x = jnp.linspace(0.0, 5.0, 25)
    rng = np.random.default_rng(1)
    y0 = jnp.asarray(1.3 * np.exp(-np.asarray(x) / 1.7) + sigma * rng.standard_normal(25))
    direction = jnp.asarray(rng.standard_normal(25))

    def residuals(p, x, y):
        return (y - p["A"] * jnp.exp(-x / p["L"])) / sigma

    free = least_squares(residuals, {"A": Param(1.0), "L": Param(1.0, min=0.1)}, args=(x, y0))
    L, sL = float(free.values["L"]), float(free.stderr["L"])
    rows = []
    for offset in (0.001, 0.009, 0.1, 1.0, -0.5, -2.0):
        hi = L + offset * sL

        def fit_of(y, hi=hi):
            r = least_squares(residuals, {"A": Param(1.0), "L": Param(1.0, min=0.1, max=hi)}, args=(x, y))
            return jnp.stack([r.values["A"], r.values["L"], r.stderr["L"]])

        exact = np.asarray(jax.jacrev(fit_of)(y0) @ direction)
        # a step that keeps the refits on the optimum's side of the bound (dL ~ 0.8 per unit
        # step: the refits' L moves by ~h, the bound is |offset| sL ~ 0.025 |offset| away)
        h = 1e-4 * min(1.0, abs(offset) / 0.1)
        fd = np.asarray((fit_of(y0 + h * direction) - fit_of(y0 - h * direction)) / (2 * h))
        rows.append({"offset": offset, "h": h, "dA": float(exact[0]), "dA_fd": float(fd[0]), "dL": float(exact[1]),
                     "dL_fd": float(fd[1]), "stderr_L": float(fit_of(y0)[2])})
    return {"rows": rows, "stderr_L": sL}


def section_gradients(data: dict) -> list[str]:
    lines = ["## 4. Derivatives through a fit next to a bound", "",
             "y = A exp(-x/L) + noise (25 points, sigma 0.02), L's upper bound placed `offset` error bars "
             "from the unconstrained optimum (positive: beyond it, so the optimum is interior; negative: "
             "inside it, so the bound is active). Directional derivatives of the fitted values with "
             "respect to the data by `jax.jacrev` through `least_squares`, against central differences "
             "of refits (step h along a random direction, small enough that the refits stay on the optimum's side of the bound). An interior optimum keeps its error bar and exact derivatives however "
             "close the bound; an active bound holds L (no error bar, derivative 0).", "",
             "| offset (error bars) | stderr L | h | dA exact | dA refits | dL exact | dL refits |",
             "|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        lines.append(f"| {r['offset']:+g} | {r['stderr_L']:.4g} | {r['h']:.0e} | {r['dA']:.6g} | {r['dA_fd']:.6g} | "
                     f"{r['dL']:.6g} | {r['dL_fd']:.6g} |")
    lines.append("")
    return lines


# --------------------------------------------------------------------------------------------
# 5. which observables are fidelity-independent


def _depth_of(log_v, n, drop):
    """Where ``log_v`` on layers ``n`` has fallen by ``drop`` below its wall value (linear
    interpolation between layers, as the grid fidelities evaluate the model)."""
    target = log_v[0] - drop
    j = int(np.argmax(log_v <= target))
    a, b = log_v[j - 1], log_v[j]
    return float(n[j - 1] + (a - target) / (a - b))


def study_fidelity(quick: bool, progress=True) -> dict:
    count = 40 if quick else 300
    lam, lam_star = 8.0, 1.5  # depths of 0.8 to 5 layers (at lam_star = 2 the coupled model has no solution)
    grid = np.arange(200)
    true_log = np.asarray(couette.profile(grid, lam=lam, lam_star=lam_star, fidelity="coupled").log_v)
    truth = {"lam": lam, **{name: _depth_of(true_log, grid, drop) for name, drop in
                            (("depth_half", math.log(2)), ("depth_e", 1.0), ("depth_percent", math.log(100)))}}
    v = np.exp(true_log[: N.size])
    ve = V_REL * v + V_FLOOR
    rng = np.random.default_rng(500)
    table = pd.concat([pd.DataFrame({"profile_id": f"p{i:04d}", "n": N, "v": v + ve * rng.normal(size=N.size),
                                     "v_err": ve}) for i in range(count)], ignore_index=True)
    out = {"truth": truth, "simulated": count, "params": {"lam": lam, "lam_star": lam_star}}
    for fid in ("one_sided", "symmetric", "coupled"):
        scene = {"scene": "couette", "fidelity": fid, "data": {"velocity": {}}}
        out[fid] = _estimates(granjax.fit_scene(scene, data={"velocity": table}, progress=False).profiles, truth)
        if progress:
            print(f"  fidelity: {fid} done", flush=True)
    return out


def section_fidelity(data: dict) -> list[str]:
    truth, par = data["truth"], data["params"]
    lines = ["## 5. Which observables do not depend on the fidelity", "",
             f"{data['simulated']} velocity profiles drawn from the **coupled** model (lam = {par['lam']:g}, "
             f"lam_star = {par['lam_star']:g}, 20 layers, noise 5 % + 1e-4 with a `v_err` column) and fitted at each fidelity. The truth of a "
             "depth is the crossing of the generating profile; mean pull z = (estimate - truth) / stderr "
             "(0 where unbiased) and the coverage of value +- 1.96 stderr (95 % where the error bars are "
             "right). `lam_star` is left out: it means something else at each fidelity.", "",
             "| fitted fidelity | observable | truth | mean estimate | mean z | 95 % coverage |",
             "|---|---|---|---|---|---|"]
    for fid in ("one_sided", "symmetric", "coupled"):
        if fid not in data:
            continue
        for k, t in truth.items():
            v, s = np.asarray(data[fid][k]["value"]), np.asarray(data[fid][k]["stderr"])
            good = np.isfinite(v) & np.isfinite(s) & (s > 0)
            z = (v[good] - t) / s[good]
            lines.append(f"| {fid} | {k} | {t:.4g} | {np.mean(v[good]):.4g} | "
                         f"{np.mean(z):+.2f} ± {np.std(z, ddof=1) / math.sqrt(z.size):.2f} | {_pct(np.abs(z) <= 1.96)} |")
    lines.append("")
    return lines


STUDIES = {
    "shared_lambda": (study_shared_lambda, section_shared_lambda),
    "gof": (study_gof, section_gof),
    "coverage": (study_coverage, section_coverage),
    "gradients": (study_gradients, section_gradients),
    "fidelity": (study_fidelity, section_fidelity),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (minutes)")
    ap.add_argument("--only", nargs="*", choices=list(STUDIES), help="rerun only these studies")
    ap.add_argument("--out", type=Path, default=DOCS, help="folder for validation.md and validation.json")
    ap.add_argument("--report", action="store_true", help="only rebuild validation.md from validation.json")
    ap.add_argument("--cases", nargs="*", help="shared_lambda: rerun only the cases whose name contains one "
                    "of these words (the others are kept from validation.json)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    store = args.out / "validation.json"
    kept = json.loads(store.read_text()) if store.exists() else {}
    for name, (study, _) in STUDIES.items():
        if args.report or (args.only and name not in args.only):
            continue
        t0 = time.perf_counter()
        print(f"{name} ...", flush=True)
        if args.cases and name == "shared_lambda" and name in kept:
            data = {**kept[name]["data"], **study(args.quick, cases=args.cases)}
        else:
            data = study(args.quick)
        seconds = time.perf_counter() - t0
        if all(isinstance(d, dict) and "seconds" in d for d in data.values()):
            seconds = sum(d["seconds"] for d in data.values())  # every case, the kept ones too
        kept[name] = {"data": data, "quick": args.quick, "seconds": seconds, "granjax": granjax.__version__}
        store.write_text(json.dumps(kept))
    lines = ["# Validation report", "",
             "Monte-Carlo studies behind granjax's statistical claims, regenerated by "
             "`python -m benchmarks.validation` (or `make validation`; `--only NAME` reruns one study). "
             "Rates are given with their binomial error sqrt(p (1 - p) / K), K the number of simulated "
             "scenes in the row. References are the truth the data were drawn from and scipy.stats' laws.", ""]
    for name, (_, section) in STUDIES.items():
        if name in kept:
            k = kept[name]
            lines += section(k["data"])
            lines += [f"*{'quick run; ' if k['quick'] else ''}{k['seconds']:.0f} s, granjax {k['granjax']}*", ""]
    (args.out / "validation.md").write_text("\n".join(lines))
    print(f"wrote {args.out / 'validation.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
