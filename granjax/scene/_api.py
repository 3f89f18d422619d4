"""Public entry points: fit_scene, simulate_scene, compare_scene, validate_scene."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .._errors import DataError
from . import _couette_scene as C
from . import _incline_scene as I
from ._load import Scene, load_scene
from ._result import SceneResult

__all__ = ["fit_scene", "simulate_scene", "compare_scene", "validate_scene", "load_scene"]


def _pspec(specs, res=None):
    out = {}
    for k, s in specs.items():
        d = {"value": float(res.values[k]) if res is not None else float(s.value),
             "stderr": (float(res.stderr[k]) if res is not None and s.vary else None),
             "min": s.min, "max": s.max, "vary": bool(s.vary)}
        if s.unit:
            d["unit"] = s.unit
        if s.doc:
            d["doc"] = s.doc
        if res is not None:
            reason = res.stderr_reason.get(k, "")
            if reason and s.vary:
                d["stderr_reason"] = reason
        out[k] = d
    return out


def _stats(res, n_free=None):
    if res is None:
        return {"chi2": None, "dof": None, "redchi": None, "aic": None, "bic": None,
                "n_points": 0, "n_free": 0, "converged": None, "message": None, "n_steps": None,
                "absolute_sigma": None}
    return {"chi2": res.chi2, "dof": res.dof, "redchi": res.redchi, "aic": res.aic, "bic": res.bic,
            "n_points": res.ndata, "n_free": len(res.free), "converged": res.converged,
            "message": res.message, "n_steps": res.n_steps, "absolute_sigma": res.absolute_sigma}


def _table_info(scene: Scene, rules: dict) -> dict:
    out = {}
    for name, t in scene.tables.items():
        info = {"kind": t.kind, "files": t.files, "n_rows": int(len(t.df)),
                "n_profiles": t.n_profiles, "notes": t.notes}
        if name in rules:
            info["errors"] = rules[name]
        out[name] = info
    return out


def _check_options(options: dict):
    loss = options.get("loss", "linear")
    return loss, options.get("max_steps")


def fit_scene(scene, data=None, *, fidelity=None, progress=None, base_dir=None) -> SceneResult:
    """Fit a scene: a TOML path or a dict (tables may be given as pandas DataFrames in ``data``).

    Returns the :class:`~granjax.scene.SceneResult` that ``granjax fit`` writes as result.json.
    Bad input raises :class:`~granjax.DataError` (the CLI's exit code 2). ``fidelity`` overrides
    the scene's (Couette); ``progress``: tqdm bars for multi-profile tables (None: only on a
    terminal).
    """
    sc = load_scene(scene, data, base_dir=base_dir)
    loss, max_steps = _check_options(sc.options)
    if sc.kind == "couette":
        if any(t.multi for t in sc.tables.values()):
            return _fit_couette_batch(sc, fidelity, loss, max_steps, progress)
        return _fit_couette(sc, fidelity, loss, max_steps)
    return _fit_incline(sc, loss, max_steps, progress)


def _fit_couette_batch(sc, fidelity, loss, max_steps, progress):
    ids, probs, results, requested, chosen, reason, sig = C.fit_batch(
        sc, fidelity=fidelity, loss=loss, max_steps=max_steps, progress=progress)
    batch = C.batch_table(ids, probs, results, chosen)
    notes = [n for t in sc.tables.values() for n in t.notes]
    nonconv = int((~batch["converged"].astype(bool)).sum())
    if nonconv:
        notes.append(f"{nonconv} of {len(ids)} profile fit(s) did not converge (see profiles.csv)")
    rules = {}
    for p in probs:
        for k, v in p.error_rules.items():
            rules.setdefault(k, v)
    opts = {"fidelity_requested": requested, "fidelity": chosen, "fidelity_reason": reason,
            "layers_computed": probs[0].n_grid, "wall_at": probs[0].wall, "loss": loss,
            "residuals": "linear space: (value - model) / sigma", "n_profiles": len(ids)}
    model = (f"Couette " + " + ".join(t for t in ("velocity", "density") if t in sc.tables)
             + f": {chosen}, {len(ids)} profiles")
    return SceneResult(scene="couette", scene_file=None if sc.path is None else str(sc.path),
                       title=sc.title, status="fit", model=model, parameters={}, derived={},
                       correlation=None, statistics=_stats(None), options=opts,
                       tables=_table_info(sc, rules), notes=notes, batch=batch,
                       curves=C.batch_curves(ids, probs, results, chosen, sig))


def _fit_couette(sc, fidelity, loss, max_steps):
    prob, res, requested, chosen, reason, sv, sr = C.fit(sc, fidelity=fidelity, loss=loss, max_steps=max_steps)
    curves = C.curves(prob, res.values, chosen, sv, sr)
    trunc = C.truncation(prob, res.values, chosen)
    n_layers = prob.n_grid
    opts = {"fidelity_requested": requested, "fidelity": chosen, "fidelity_reason": reason,
            "layers_computed": n_layers, "wall_at": prob.wall,
            "truncation_error_bound_ln_v": trunc, "loss": loss,
            "residuals": "linear space: (value - model) / sigma"}
    notes = list(prob.notes) + [n for t in sc.tables.values() for n in t.notes]
    at_bound = [k for k, r in res.stderr_reason.items() if "at bound" in r]
    if at_bound:
        notes.append(f"parameter(s) {', '.join(at_bound)} at a bound: the data prefer a value beyond it "
                     "(no error bar); see README of the fit")
    names = {"one_sided": "one-sided layer model (velsol)", "symmetric": "symmetric recursion (vcouette1)",
             "coupled": "coupled free-volume closure"}
    model = "Couette " + " + ".join(t for t in ("velocity", "density") if t in sc.tables) + ": " + names[chosen]
    return SceneResult(scene="couette", scene_file=None if sc.path is None else str(sc.path), title=sc.title,
                       status="fit", model=model, parameters=_pspec(prob.specs, res),
                       derived=C.derived(prob, res), correlation=res.correlation, statistics=_stats(res),
                       options=opts, tables=_table_info(sc, prob.error_rules), notes=notes, curves=curves)


def _fit_incline(sc, loss, max_steps, progress):
    prob = I.InclineProblem(sc)
    res = None
    scale = {}
    curves = {}
    derived = {}
    rules = dict(prob.error_rules)
    notes = list(prob.notes) + [n for t in sc.tables.values() for n in t.notes]
    tables_extra = {}
    params = {}
    if prob.has_global:
        res, scale = I.fit_global(prob, loss, max_steps)
        curves.update({("flows" if k == "flow" else k): v for k, v in I.global_curves(prob, res.values, scale).items()})
        derived = I.global_derived(prob, res)
        params = _pspec(prob.specs, res)
        stopped = I.stopped_runs(prob, res.values)
        if stopped:
            tables_extra["stopped_runs"] = stopped
            bad = [s for s in stopped if not s["consistent"]]
            notes.append(f"{len(stopped)} stopped run(s) (u <= 0); {len(stopped) - len(bad)} lie below the "
                         "fitted h_stop(theta), as they should" + (
                             f"; {len(bad)} lie above it (h > h_stop): " + ", ".join(
                                 f"row {b['row']} (theta {b['theta_deg']:g}, h {b['h']:g}, h_stop {b['h_stop_fitted']:.3g})"
                                 for b in bad) if bad else ""))
    batch = None
    if prob.profiles is not None:
        pp = prob.profiles
        results = pp.fit(loss=loss, max_steps=max_steps, progress=progress)
        batch = pp.table(results)
        curves["profile"] = pp.curves(results)
        rules["profile"] = pp.error_rule
        nonconv = int((~batch["converged"]).sum())
        if nonconv:
            notes.append(f"{nonconv} profile fit(s) did not converge (see profiles.csv)")
        if res is None and len(results) == 1:
            res = results[0]
            params = _pspec(pp.specs(0), res)
            a, ea = res.values["amplitude"], res.stderr["amplitude"]
            derived["xi"] = {"value": 1.0 / a if a > 0 else math.inf,
                             "stderr": ea / a ** 2 if a > 0 else math.nan,
                             "doc": "coherence length xi = 1/amplitude (amplitude 1 convention)",
                             "unit": sc.units["length"]}
    opts = {"xi_family": prob.family, "froude": prob.convention, "angle_factor": prob.angle_factor,
            "g_data_units": prob.g, "units": {k: v for k, v in sc.units.items() if k != "g_eff"},
            "base_slip": bool(sc.options.get("base_slip", False)), "loss": loss,
            "fidelity_requested": None, "fidelity": None, "fidelity_reason": None}
    tinfo = _table_info(sc, rules)
    if "flow" in tinfo and "stopped_runs" in tables_extra:
        tinfo["flow"]["stopped_runs"] = tables_extra["stopped_runs"]
    parts = []
    if prob.has_global:
        parts.append(f"flow rule / h_stop ({prob.family})")
    if prob.profiles is not None:
        parts.append(f"Bagnold profile{'s' if len(prob.profiles.ids) > 1 else ''}")
    return SceneResult(scene="incline", scene_file=None if sc.path is None else str(sc.path), title=sc.title,
                       status="fit", model="incline: " + " + ".join(parts), parameters=params, derived=derived,
                       correlation=res.correlation if res is not None else None, statistics=_stats(res),
                       options=opts, tables=tinfo, notes=notes, batch=batch, curves=curves)


def validate_scene(scene, data=None, *, base_dir=None) -> Scene:
    """Check a scene and its tables (schemas, units, parameters) without fitting; returns it."""
    sc = load_scene(scene, data, base_dir=base_dir)
    if sc.kind == "couette":
        C.CouetteProblem(sc)
    else:
        I.InclineProblem(sc)
    return sc


def simulate_scene(scene, data=None, *, fidelity=None, base_dir=None) -> SceneResult:
    """Model curves for the scene's parameter values (no fit), at the data's positions."""
    sc = load_scene(scene, data, base_dir=base_dir)
    if sc.kind == "couette":
        prob = C.CouetteProblem(sc)
        fid = fidelity or sc.raw.get("fidelity", "auto")
        fid = "one_sided" if fid == "auto" else fid
        values = {k: s.value for k, s in prob.specs.items()}
        curves = C.curves(prob, values, fid, getattr(prob, "sv", None), getattr(prob, "sr", None))
        _, _, exists, _ = prob.model_at(values, np.arange(prob.n_grid - 1), fid) if prob.has_v else (0, 0, True, 0)
        notes = [] if exists else [f"the {fid} model has no solution at these parameter values"]
        return SceneResult(scene="couette", scene_file=None if sc.path is None else str(sc.path), title=sc.title,
                           status="simulate", model=f"Couette {fid}", parameters=_pspec(prob.specs),
                           derived={}, correlation=None, statistics=_stats(None),
                           options={"fidelity_requested": fid, "fidelity": fid, "fidelity_reason": "simulate"},
                           tables=_table_info(sc, prob.error_rules), notes=notes, curves=curves)
    prob = I.InclineProblem(sc)
    curves, params = {}, {}
    if prob.has_global:
        values = {k: s.value for k, s in prob.specs.items()}
        curves.update({("flows" if k == "flow" else k): v for k, v in I.global_curves(prob, values, {}).items()})
        params = _pspec(prob.specs)
    if prob.profiles is not None:
        pp = prob.profiles
        frames = []
        for i, pid in enumerate(pp.ids):
            sp = pp.specs(i)
            z, v, s, mask, h, th = pp.arrays(i)
            grid = np.linspace(0.0, h, 101)
            vals = {k: x.value for k, x in sp.items()}
            m = np.asarray(I._bagnold(vals, grid, h, th, angle_factor=pp.angle_factor, g=pp.g))
            frames.append(pd.DataFrame({"profile_id": str(pid), "z": grid, "v_model": m}))
        curves["profile_model"] = pd.concat(frames, ignore_index=True)
    return SceneResult(scene="incline", scene_file=None if sc.path is None else str(sc.path), title=sc.title,
                       status="simulate", model="incline", parameters=params, derived={}, correlation=None,
                       statistics=_stats(None), options={"xi_family": prob.family, "froude": prob.convention,
                                                         "fidelity_requested": None, "fidelity": None,
                                                         "fidelity_reason": None},
                       tables=_table_info(sc, prob.error_rules), notes=[], curves=curves)


def compare_scene(scene, data=None, *, base_dir=None, progress=None) -> pd.DataFrame:
    """Rank the scene's model against the baselines by AIC and BIC (lowest first).

    Couette: the scene model (chosen fidelity) vs a pure exponential and a Gaussian centred on
    the wall, all on the velocity table with the same error bars. Incline: the three xi families
    on the flow/h_stop/h_start tables; for profile tables the Bagnold profile vs a linear one
    (AIC/BIC summed over the profiles). AIC = n ln(chi2/n) + 2k, BIC = n ln(chi2/n) + k ln n
    (granjax.fit's convention); delta_aic is relative to the best model of the same data.
    """
    sc = load_scene(scene, data, base_dir=base_dir)
    loss, max_steps = _check_options(sc.options)
    rows = []
    if sc.kind == "couette":
        fits, info = C.compare(sc, loss=loss, max_steps=max_steps)
        for name, r, formula in fits:
            rows.append({"data": "velocity", "model": name, "formula": formula, "k": len(r.free),
                         "n": r.ndata, "chi2": r.chi2, "aic": r.aic, "bic": r.bic, "converged": r.converged,
                         "parameters": ", ".join(f"{k}={r.values[k]:.4g}" for k in r.free)})
    else:
        prob0 = I.InclineProblem(sc)
        if prob0.has_global:
            for fam in I.FAMILIES:
                sub = dict(sc.raw)
                sub["xi_family"] = fam
                params = dict(sc.parameters)
                if fam != prob0.family:  # the scene's parameters belong to its own family
                    keep = {"beta"} if "beta" in params else set()
                    params = {k: v for k, v in params.items() if k in keep}
                    if "flow" in sc.tables and "h_stop" not in sc.tables:
                        lp = I.LENGTH_PARAM[fam]
                        params[lp] = {"value": 1.0, "vary": False}
                sc2 = Scene(kind=sc.kind, path=sc.path, base_dir=sc.base_dir, raw={**sub, "parameters": params},
                            tables={k: t for k, t in sc.tables.items() if k != "profile"}, units=sc.units,
                            options=sc.options, parameters=params, title=sc.title)
                try:
                    p = I.InclineProblem(sc2, family=fam)
                    r, _ = I.fit_global(p, loss, max_steps)
                    rows.append({"data": "+".join(k for k in sc.tables if k != "profile"), "model": fam,
                                 "formula": {"rational": "h_stop = L (mu_2 - t)/(t - mu_1)",
                                             "exponential": "h_stop = A ln((mu_2 - mu_1)/(t - mu_1))",
                                             "power": "h_stop = xi_0 (t - mu_0)^-nu"}[fam],
                                 "k": len(r.free), "n": r.ndata, "chi2": r.chi2, "aic": r.aic, "bic": r.bic,
                                 "converged": r.converged,
                                 "parameters": ", ".join(f"{k}={r.values[k]:.4g}" for k in r.free)})
                except DataError as exc:
                    rows.append({"data": "flow/h_stop", "model": fam, "formula": str(exc), "k": None, "n": None,
                                 "chi2": None, "aic": None, "bic": None, "converged": False, "parameters": ""})
        if prob0.profiles is not None:
            pp = prob0.profiles
            for model, formula in (("bagnold", "v = v_slip + A (2/3) F(theta) sqrt(g) (h^1.5 - (h-z)^1.5)"),
                                   ("linear", "v = v_slip + k z")):
                if model == "linear" and not pp.base_slip:
                    formula = "v = k z"
                rs = pp.fit(model=model, loss=loss, max_steps=max_steps, progress=progress)
                rows.append({"data": f"profile ({len(rs)})", "model": model, "formula": formula,
                             "k": sum(len(r.free) for r in rs), "n": sum(r.ndata for r in rs),
                             "chi2": sum(r.chi2 for r in rs), "aic": sum(r.aic for r in rs),
                             "bic": sum(r.bic for r in rs), "converged": all(r.converged for r in rs),
                             "parameters": "; ".join(", ".join(f"{k}={r.values[k]:.4g}" for k in r.free)
                                                     for r in rs[:3]) + ("; ..." if len(rs) > 3 else "")})
    df = pd.DataFrame(rows)
    if len(df):
        df["delta_aic"] = df["aic"] - df.groupby("data")["aic"].transform("min")
        df["delta_bic"] = df["bic"] - df.groupby("data")["bic"].transform("min")
        df = df.sort_values(["data", "aic"], kind="stable").reset_index(drop=True)
        df["rank"] = df.groupby("data").cumcount() + 1
    return df
