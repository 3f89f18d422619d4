"""Couette scenes: velocity and/or density profiles of a shear cell (physics.md §1).

Which parameters exist is decided by the tables present:

=====================  ==================================
tables                 parameters
=====================  ==================================
velocity               log_v0, lam, lam_star
density                rho_cp, a, lam
velocity + density     log_v0, lam, lam_star, rho_cp, a   (lam shared; derived sigma = s/a)
=====================  ==================================

Velocities are fitted in linear space, ``(v - v_model)/sigma_v``: deep creeping layers at zero or
slightly below it are ordinary data points (no logarithm of the data is taken). Where a table
has no error column its errors come from the rule of :func:`granjax.scene._load.sigmas`, scaled
per table so that the table's own best fit has chi2/dof = 1 (the scale is recorded).

``fidelity = "auto"``: fit the cheapest fidelity, evaluate the next one at that best fit; if
the two differ by less than one error bar at every data point the cheaper one is kept,
otherwise the next one is fitted and the test repeated (one_sided -> symmetric -> coupled).
The choice and its reason (the largest difference in units of the error bars) are recorded.
Layers are computed only down to the deepest data layer (plus the model's own tail, whose
truncation error ``couette.profile`` bounds; the bound at the best fit is recorded).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from .. import couette
from .._errors import DataError, FitError, NoSolutionError
from ._engine import ParamSpec, run_fit
from ._load import Problems, sigmas

FIDELITY_ORDER = ("one_sided", "symmetric", "coupled")
_BAD = 1.0e3  # residual assigned to every point where the model has no solution


def parameter_names(tables) -> list[str]:
    names = []
    if "velocity" in tables:
        names += ["log_v0", "lam", "lam_star"]
    if "density" in tables:
        names += ["rho_cp", "a"] + ([] if "lam" in names else ["lam"])
    return names


# --------------------------------------------------------------------------------------------
# model evaluation (pure jnp; static: fidelity, grid size, wall, which tables)


def _layers_model(values, n, *, fidelity, n_grid, wall, integer):
    """(log_v, phi, exists, truncation_error) at layer positions n (float array)."""
    lam, lam_star = values["lam"], values["lam_star"]
    log_v0 = values.get("log_v0", 0.0)
    if fidelity == "one_sided" and wall is None:
        log_v = log_v0 - n / lam_star - n * (n + 1.0) / (2.0 * lam)
        return log_v, jnp.exp(-n / lam), jnp.asarray(True), jnp.asarray(0.0)
    grid = jnp.arange(n_grid)
    prof = couette.profile(grid, lam=lam, lam_star=lam_star, log_v0=log_v0, fidelity=fidelity,
                           n_layers=n_grid, wall_at=wall)
    if integer:
        idx = n.astype(jnp.int32)
        log_v, phi = prof.log_v[idx], prof.phi[idx]
    else:
        finite = jnp.where(jnp.isfinite(prof.log_v), prof.log_v, -1e4)
        log_v = jnp.interp(n, grid.astype(n.dtype), finite)
        phi = jnp.interp(n, grid.astype(n.dtype), prof.phi)
    return log_v, phi, prof.exists, jnp.max(prof.truncation_error)


def _residuals(values, vel, dens, *, fidelity, n_grid, wall, integer, has_v, has_rho):
    parts = []
    exists = jnp.asarray(True)
    if has_v:
        n, v, sv = vel
        log_v, _, ex, _ = _layers_model(values, n, fidelity=fidelity, n_grid=n_grid, wall=wall,
                                        integer=integer)
        exists = exists & ex
        parts.append((v - jnp.exp(log_v)) / sv)
    if has_rho:
        n, rho, sr = dens
        if has_v:
            _, phi, ex, _ = _layers_model(values, n, fidelity=fidelity, n_grid=n_grid, wall=wall,
                                          integer=integer)
            exists = exists & ex
        else:
            phi = jnp.exp(-n / values["lam"])
        parts.append((rho - couette.density(phi, rho_cp=values["rho_cp"], a=values["a"])) / sr)
    r = jnp.concatenate(parts)
    return jnp.where(exists, r, _BAD)


@functools.lru_cache(maxsize=None)
def residual_fn(fidelity, n_grid, wall, integer, has_v, has_rho):
    """A hashable, cached residual function (one jit entry per static configuration)."""
    return functools.partial(_residuals, fidelity=fidelity, n_grid=n_grid, wall=wall,
                             integer=integer, has_v=has_v, has_rho=has_rho)


# --------------------------------------------------------------------------------------------


class CouetteProblem:
    """Arrays, error bars and parameter specs of one Couette scene."""

    def __init__(self, scene):
        self.scene = scene
        t = scene.tables
        self.notes: list[str] = []
        self.has_v = "velocity" in t
        self.has_rho = "density" in t
        for name in t:
            if t[name].multi:  # a bug: multi-profile scenes go through split_profiles first
                raise DataError(f"Invalid input in scene {scene.label}: table {name!r} holds "
                                f"{t[name].n_profiles} profiles (profile_id); fit it with "
                                "fit_batch (granjax.fit_scene does).")
        ns = []
        self.error_rules = {}
        if self.has_v:
            df = t["velocity"].df.sort_values("n")
            self.v_n = df["n"].to_numpy(float)
            self.v = df["v"].to_numpy(float)
            self.sv, self.error_rules["velocity"] = sigmas(t["velocity"], self.v)
            ns.append(self.v_n)
        if self.has_rho:
            df = t["density"].df.sort_values("n")
            self.r_n = df["n"].to_numpy(float)
            self.rho = df["rho"].to_numpy(float)
            self.sr, self.error_rules["density"] = sigmas(t["density"], self.rho)
            ns.append(self.r_n)
        alln = np.concatenate(ns)
        self.integer = bool(np.all(alln == np.round(alln)))
        self.n_grid = int(math.ceil(alln.max())) + 2
        wall = scene.options.get("wall_at")
        self.wall = None if wall is None else int(wall)
        if self.wall is not None and alln.max() >= self.wall:
            raise DataError(f"Invalid input in scene {scene.label}: options.wall_at = {self.wall} "
                            f"but the data reach layer {alln.max():g}; the stationary wall must be "
                            "below every data layer.")
        if self.wall is not None:
            self.n_grid = self.wall
        self.specs = self._specs()

    # -- parameters ---------------------------------------------------------------------------
    def _defaults(self) -> dict[str, ParamSpec]:
        d: dict[str, ParamSpec] = {}
        if self.has_v:
            v0 = float(self.v[np.argmin(self.v_n)])
            v0 = v0 if v0 > 0 else float(np.max(np.abs(self.v)))
            ok = (self.v > 3 * self.sv) & (self.v > 0)
            lam, lam_star = 2.0, 1.0
            if ok.sum() >= 3:
                c2, c1, _ = np.polyfit(self.v_n[ok], np.log(self.v[ok]), 2)
                lam = -1.0 / (2.0 * c2) if c2 < -1e-3 else 50.0
                inv = -c1 - 1.0 / (2.0 * lam)
                lam_star = 1.0 / inv if inv > 1e-3 else 50.0
            lam = float(np.clip(lam, 0.05, 150.0))
            lam_star = float(np.clip(lam_star, 0.05, 150.0))
            lv = math.log(v0)
            d["log_v0"] = ParamSpec(lv, lv - 20.0, lv + 20.0, doc="ln of the wall-layer velocity v_0")
            d["lam"] = ParamSpec(lam, 0.02, 200.0, unit="layers", doc="free-volume decay length lambda")
            d["lam_star"] = ParamSpec(lam_star, 0.02, 200.0, unit="layers",
                                      doc="velocity coupling length lambda_*")
        if self.has_rho:
            rmax = float(np.max(self.rho))
            rmin = float(np.min(self.rho))
            d["rho_cp"] = ParamSpec(rmax, 0.5 * rmax, 2.0 * rmax, doc="close-packed density (bulk)")
            d["a"] = ParamSpec(float(np.clip(1 - rmin / rmax, 0.01, 0.9)), 0.0, 1.0,
                               doc="free-volume fraction of the wall layer")
            if "lam" not in d:
                d["lam"] = ParamSpec(2.0, 0.02, 200.0, unit="layers", doc="free-volume decay length lambda")
        return d

    def _specs(self) -> dict[str, ParamSpec]:
        d = self._defaults()
        probs = Problems(f"scene {self.scene.label}")
        for name, given in self.scene.parameters.items():
            if name not in d:
                have = " and ".join(t for t in ("velocity", "density") if t in self.scene.tables)
                probs.add(f"key parameters.{name}: no table of this scene constrains {name!r} (with "
                          f"{have} data the parameters are {', '.join(d)}); remove it or add the "
                          "table that measures it")
                continue
            spec = d[name]
            if isinstance(given, dict):
                spec = ParamSpec(float(given["value"]), given.get("min", spec.min),
                                 given.get("max", spec.max), bool(given.get("vary", True)),
                                 spec.unit, spec.doc)
            else:
                spec = ParamSpec(float(given), spec.min, spec.max, True, spec.unit, spec.doc)
            d[name] = spec
        from ._engine import check_params

        n_points = (len(self.v) if self.has_v else 0) + (len(self.rho) if self.has_rho else 0)
        check_params(d, self.scene.label, probs, n_points=n_points)
        probs.raise_if_any()
        return d

    # -- evaluation ---------------------------------------------------------------------------
    def args(self, sv=None, sr=None):
        vel = (jnp.asarray(self.v_n), jnp.asarray(self.v), jnp.asarray(self.sv if sv is None else sv)) \
            if self.has_v else None
        dens = (jnp.asarray(self.r_n), jnp.asarray(self.rho), jnp.asarray(self.sr if sr is None else sr)) \
            if self.has_rho else None
        return (vel, dens)

    def fn(self, fidelity, has_v=None, has_rho=None):
        return residual_fn(fidelity, self.n_grid, self.wall, self.integer,
                           self.has_v if has_v is None else has_v,
                           self.has_rho if has_rho is None else has_rho)

    def model_at(self, values, n, fidelity):
        n = jnp.asarray(np.asarray(n, float))
        integer = bool(np.all(np.asarray(n) == np.round(np.asarray(n))))
        vals = dict(values)
        if "lam_star" not in vals:  # density only
            phi = jnp.exp(-n / vals["lam"])
            return None, np.asarray(phi), True, 0.0
        try:
            log_v, phi, ex, trunc = _layers_model(vals, n, fidelity=fidelity, n_grid=self.n_grid,
                                                  wall=self.wall, integer=integer)
        except NoSolutionError:
            nan = np.full(np.shape(n), np.nan)
            return nan, nan, False, math.nan
        return np.asarray(log_v), np.asarray(phi), bool(ex), float(trunc)


def _starts(specs):
    """Multistart: the given start plus a small grid in (lam, lam_star); the profiles of the two
    tables can pull lam apart, which makes the joint chi2 multimodal."""
    out = [specs]
    grid = [(lam, ls) for lam in (0.7, 5.0, 100.0) for ls in (0.4, 3.0, 100.0)]
    for lam, ls in grid:
        new = dict(specs)
        for k, v in (("lam", lam), ("lam_star", ls)):
            sp = specs.get(k)
            if sp is None or not sp.vary:
                continue
            v = float(np.clip(v, sp.min if sp.min is not None else -np.inf, sp.max if sp.max is not None else np.inf))
            new[k] = ParamSpec(v, sp.min, sp.max, sp.vary, sp.unit, sp.doc)
        out.append(new)
    return out


def _fit_one(prob: CouetteProblem, fidelity, sv, sr, loss, max_steps, specs=None, multistart=True):
    specs = prob.specs if specs is None else specs
    best = None
    for st in (_starts(specs) if multistart else [specs]):
        try:
            r = run_fit(prob.fn(fidelity), st, prob.args(sv, sr), absolute_sigma=True, loss=loss,
                        max_steps=max_steps)
        except FitError:
            continue
        if not np.isfinite(r.chi2):
            continue
        key = (not r.converged, r.chi2)
        if best is None or (r.chi2 < best.chi2 * (1 - 1e-9) and (r.converged or not best.converged)) \
                or (r.converged and not best.converged and r.chi2 <= best.chi2 * 1.01):
            best = r
        del key
    if best is None:
        raise FitError(f"the {fidelity} model could not be fitted from any start")
    return best


def _scale_errors(prob: CouetteProblem, loss, max_steps, notes):
    """Per-table error scale for tables whose errors come from the error model."""
    sv = prob.sv if prob.has_v else None
    sr = prob.sr if prob.has_rho else None
    scales = {}
    for name, has_v, has_rho in (("velocity", True, False), ("density", False, True)):
        if name not in prob.error_rules or prob.error_rules[name]["absolute_sigma"]:
            continue
        if (has_v and not prob.has_v) or (has_rho and not prob.has_rho):
            continue
        sub_names = ["log_v0", "lam", "lam_star"] if has_v else ["rho_cp", "a", "lam"]
        specs = {k: prob.specs[k] for k in sub_names}
        n_pts = len(prob.v) if has_v else len(prob.rho)
        if n_pts <= sum(s.vary for s in specs.values()):
            continue
        fn = prob.fn("one_sided", has_v=has_v, has_rho=has_rho)
        args = prob.args(sv, sr)
        args = (args[0], None) if has_v else (None, args[1])
        res = None
        for st in _starts(specs):
            try:
                r = run_fit(fn, st, args, absolute_sigma=True, loss=loss, max_steps=max_steps)
            except FitError:
                continue
            if np.isfinite(r.chi2) and (res is None or r.chi2 < res.chi2 * (1 - 1e-9)):
                res = r
        if res is None:
            continue
        s = math.sqrt(res.redchi) if res.dof > 0 and math.isfinite(res.redchi) and res.redchi > 0 else 1.0
        scales[name] = s
        if has_v:
            sv = sv * s
        else:
            sr = sr * s
        prob.error_rules[name]["scale"] = s
        prob.error_rules[name]["rule"] += (f"; scaled by {s:.4g} so that the {name} table alone "
                                           "fits with chi2/dof = 1")
    return sv, sr


def _max_dev(prob, values, fid_a, fid_b, sv, sr):
    """Largest |model_b - model_a| / sigma over the data points (inf if b has no solution)."""
    dev = 0.0
    out_b = {}
    for name, n, sig in (("velocity", getattr(prob, "v_n", None), sv), ("density", getattr(prob, "r_n", None), sr)):
        if n is None:
            continue
        la, pa, ea, _ = prob.model_at(values, n, fid_a)
        lb, pb, eb, _ = prob.model_at(values, n, fid_b)
        if not eb:
            return math.inf, f"the {fid_b} model has no solution at the {fid_a} best fit"
        if name == "velocity":
            d = np.abs(np.exp(lb) - np.exp(la)) / sig
        else:
            d = np.abs(values["rho_cp"] * values["a"] * (pb - pa)) / sig
        dev = max(dev, float(np.max(d)))
        out_b[name] = float(np.max(d))
    return dev, None


def _restart(specs, values):
    """The specs with start values moved to ``values`` (clipped into the bounds)."""
    lo = lambda s: -np.inf if s.min is None else s.min  # noqa: E731
    hi = lambda s: np.inf if s.max is None else s.max  # noqa: E731
    return {k: ParamSpec(float(np.clip(values[k], lo(s), hi(s))), s.min, s.max, s.vary, s.unit, s.doc)
            for k, s in specs.items()}


def _ladder_step(fid, nxt, devs):
    """``(reason, climb)`` of the "auto" ladder at ``fid`` given ``[(max_dev, why), ...]``, one per
    profile: keep ``fid`` when ``nxt`` has no solution or differs by less than one error bar at
    every data point of every profile."""
    scope = "the data points" if len(devs) == 1 else f"the data points of all {len(devs)} profiles"
    fits = "fit" if len(devs) == 1 else "fits"
    why = next((w for _, w in devs if w), None)
    if why:
        return f"{why}{'' if len(devs) == 1 else ' for some profile'}; keeping {fid}", False
    worst = max(d for d, _ in devs)
    if worst < 1.0:
        return (f"at the {fid} best {fits}, {nxt} differs by at most {worst:.3g} error bars (< 1) "
                f"at {scope}"), False
    return (f"at the {fid} best {fits}, {nxt} differs by up to {worst:.3g} error bars (>= 1): "
            f"going to {nxt}"), True


def fit(scene, *, fidelity=None, loss="linear", max_steps=None):
    prob = CouetteProblem(scene)
    requested = fidelity or scene.raw.get("fidelity", "auto")
    sv, sr = _scale_errors(prob, loss, max_steps, prob.notes)
    reason = None
    if not prob.has_v:
        chosen = "one_sided"
        reason = "density only: phi_n = exp(-n/lam) for every fidelity without velocity data"
        res = _fit_one(prob, chosen, sv, sr, loss, max_steps)
    elif requested != "auto":
        chosen = requested
        reason = "given in the scene"
        res = _fit_one(prob, chosen, sv, sr, loss, max_steps)
    else:
        chosen, res, reasons = None, None, []
        for i, fid in enumerate(FIDELITY_ORDER):
            start = prob.specs if res is None else _restart(prob.specs, res.values)
            try:
                cur = _fit_one(prob, fid, sv, sr, loss, max_steps, specs=start, multistart=res is None)
            except Exception as exc:  # noqa: BLE001 - a fidelity that cannot be fitted ends the ladder
                reasons.append(f"{fid} could not be fitted ({exc})")
                break
            _, _, ex, _ = prob.model_at(cur.values, prob.v_n, fid)
            if not ex:
                reasons.append(f"{fid} has no solution at its best fit")
                break
            chosen, res = fid, cur
            if i == len(FIDELITY_ORDER) - 1:
                reasons.append("coupled is the highest fidelity")
                break
            nxt = FIDELITY_ORDER[i + 1]
            text, climb = _ladder_step(fid, nxt, [_max_dev(prob, cur.values, fid, nxt, sv, sr)])
            reasons.append(text)
            if not climb:
                break
        if res is None:
            raise FitError(f"scene {scene.label}: no fidelity could be fitted: " + "; ".join(reasons))
        reason = "; ".join(reasons)
    return prob, res, requested, chosen, reason, sv, sr


def derived(prob, res):
    out = {}
    held = {k for k, r in res.stderr_reason.items() if "at bound" in r}

    class _R:  # derived values of a held (at-bound) parameter have no error bar
        @staticmethod
        def derive(fn, uses):
            v, e = res.derive(fn)
            return v, (math.nan if held & set(uses) else e)

    if prob.has_v and prob.has_rho:
        fn = lambda v: jnp.exp(-1.0 / v["lam_star"]) / v["a"]  # noqa: E731
        val, err = _R.derive(fn, ("lam_star", "a"))
        out["sigma"] = {"value": val, "stderr": err, "doc": "layer coupling sigma = exp(-1/lam_star)/a"}
    if prob.has_v:
        val, err = _R.derive(lambda v: jnp.exp(v["log_v0"]), ("log_v0",))
        out["v0"] = {"value": val, "stderr": err, "doc": "wall-layer velocity v_0 = exp(log_v0)"}
        val, err = _R.derive(lambda v: jnp.exp(-1.0 / v["lam_star"]), ("lam_star",))
        out["s"] = {"value": val, "stderr": err, "doc": "s = sigma a = exp(-1/lam_star)"}
    return out


def curves(prob, values, fidelity, sv, sr) -> dict[str, pd.DataFrame]:
    out = {}
    nmax = prob.n_grid - 2 if prob.wall is None else prob.wall - 1
    if prob.integer:
        grid = np.arange(0, int(nmax) + 1, dtype=float)
    else:
        grid = np.linspace(0.0, float(nmax), 201)
    cols = {"n": grid}
    if prob.has_v:
        for fid in FIDELITY_ORDER:
            try:
                lv, _, ex, _ = prob.model_at(values, grid, fid)
                cols[f"v_{fid}"] = np.exp(lv) if ex else np.full_like(grid, np.nan)
            except Exception:  # noqa: BLE001
                cols[f"v_{fid}"] = np.full_like(grid, np.nan)
        cols["v_model"] = cols[f"v_{fidelity}"]
    lv, phi, _, _ = prob.model_at(values, grid, fidelity)
    cols["phi_model"] = phi
    if prob.has_rho:
        cols["rho_model"] = values["rho_cp"] * (1 - values["a"] * phi)
    out["model"] = pd.DataFrame(cols)
    if prob.has_v:
        lv, _, _, _ = prob.model_at(values, prob.v_n, fidelity)
        m = np.exp(lv)
        out["velocity"] = pd.DataFrame({"n": prob.v_n, "v": prob.v, "v_err_used": sv, "v_model": m,
                                        "residual": (prob.v - m) / sv})
    if prob.has_rho:
        _, phi, _, _ = prob.model_at(values, prob.r_n, fidelity)
        m = values["rho_cp"] * (1 - values["a"] * phi)
        out["density"] = pd.DataFrame({"n": prob.r_n, "rho": prob.rho, "rho_err_used": sr,
                                       "rho_model": m, "residual": (prob.rho - m) / sr})
    return out


def truncation(prob, values, fidelity) -> float:
    if not prob.has_v:
        return 0.0
    return prob.model_at(values, prob.v_n, fidelity)[3]


# --------------------------------------------------------------------------------------------
# baselines for `granjax compare`


def _exp_res(values, n, v, s):
    return (v - jnp.exp(values["log_v0"] - n / values["ell"])) / s


def _gauss_res(values, n, v, s):
    return (v - jnp.exp(values["log_v0"] - n * n / (2.0 * values["w"] ** 2))) / s


def compare(scene, *, loss="linear", max_steps=None):
    prob, res, requested, chosen, reason, sv, sr = fit(scene, loss=loss, max_steps=max_steps)
    if not prob.has_v:
        raise DataError(f"Invalid input in scene {scene.label}: `compare` ranks velocity-profile "
                        "models (exponential, Gaussian) and needs a velocity table.")
    args = (jnp.asarray(prob.v_n), jnp.asarray(prob.v), jnp.asarray(sv))
    lv = prob.specs["log_v0"]
    rows = []
    # scene model on the velocity table alone, same error bars as the baselines
    sub = {k: prob.specs[k] for k in ("log_v0", "lam", "lam_star")}
    sub = {k: ParamSpec(float(np.clip(res.values[k], s.min, s.max)), s.min, s.max, s.vary) for k, s in sub.items()}
    m = run_fit(prob.fn(chosen, has_v=True, has_rho=False), sub, (prob.args(sv, sr)[0], None),
                absolute_sigma=True, loss=loss, max_steps=max_steps)
    rows.append((f"granjax {chosen}", m, "ln v = ln v0 - n/lam_star - n(n+1)/(2 lam)" if chosen == "one_sided"
                 else f"{chosen} recursion"))
    e = run_fit(_exp_res, {"log_v0": lv, "ell": ParamSpec(2.0, 0.01, 1e3)}, args,
                absolute_sigma=True, loss=loss, max_steps=max_steps)
    rows.append(("exponential", e, "v = v0 exp(-n/ell)"))
    g = run_fit(_gauss_res, {"log_v0": lv, "w": ParamSpec(2.0, 0.01, 1e3)}, args,
                absolute_sigma=True, loss=loss, max_steps=max_steps)
    rows.append(("gaussian", g, "v = v0 exp(-n^2/(2 w^2))"))
    return rows, {"table": "velocity", "errors": prob.error_rules.get("velocity"),
                  "fidelity": chosen, "fidelity_reason": reason}


# --------------------------------------------------------------------------------------------
# many profiles (a profile_id column): one vmapped batch per table shape


def split_profiles(scene):
    """``(ids, scenes)``: one single-profile scene per ``profile_id``.

    A table without a ``profile_id`` column is shared by every profile; a table with ids must
    hold every id that another table has.
    """
    multi = {k: t for k, t in scene.tables.items() if t.multi}
    ids = list(dict.fromkeys(pid for t in multi.values() for pid in t.df["profile_id"]))
    # a one-profile table is shared by all profiles only when it has no profile_id of its own
    multi.update({k: t for k, t in scene.tables.items()
                  if not t.multi and set(t.df["profile_id"]) != {"all"}})
    probs = Problems(f"scene {scene.label}")
    for name, t in multi.items():
        missing = [p for p in ids if p not in set(t.df["profile_id"])]
        if missing:
            probs.add(f"table {name!r} has no rows for profile_id {', '.join(map(str, missing[:5]))} "
                      "that another table has", file=t.files[0] if t.files else None)
    probs.raise_if_any()
    scenes = []
    for pid in ids:
        tables = {k: (dataclasses.replace(t, df=t.df[t.df["profile_id"] == pid]) if k in multi else t)
                  for k, t in scene.tables.items()}
        scenes.append(dataclasses.replace(scene, tables=tables, title=f"{scene.title or scene.label} "
                                          f"[profile {pid}]"))
    return ids, scenes


def _union_bounds(specs_list):
    """Same bounds for every member of a batch (the fit's transforms are static): the union."""
    out = []
    for specs in specs_list:
        new = {}
        for k, sp in specs.items():
            los = [s[k].min for s in specs_list]
            his = [s[k].max for s in specs_list]
            lo = None if any(x is None for x in los) else min(los)
            hi = None if any(x is None for x in his) else max(his)
            new[k] = ParamSpec(sp.value, lo, hi, sp.vary, sp.unit, sp.doc)
        out.append(new)
    return out


def _batch_fit(probs, fid, specs_list, sigmas_list, loss, max_steps, progress, starts=True):
    """Best of the multistart grid for every profile, each start one vmapped batch per shape."""
    from ._engine import run_batch

    best = [None] * len(probs)
    groups: dict = {}
    for i, p in enumerate(probs):
        key = (len(getattr(p, "v", ())), len(getattr(p, "rho", ())))
        groups.setdefault(key, []).append(i)
    grid = list(zip(*[_starts(sp) for sp in specs_list])) if starts else [tuple(specs_list)]
    for idx in groups.values():
        fn = probs[idx[0]].fn(fid)
        args = [probs[i].args(*sigmas_list[i]) for i in idx]
        for k, start in enumerate(grid):
            outs = run_batch(fn, _union_bounds([start[i] for i in idx]), args, loss=loss,
                             max_steps=max_steps, progress=progress if k == 0 else False,
                             chunk=min(len(idx), 256), desc=f"{len(idx)} profiles ({fid})")
            for i, r in zip(idx, outs):
                b = best[i]
                if not np.isfinite(r.chi2):
                    continue
                if b is None or (r.converged and not b.converged) or (
                        r.converged == b.converged and r.chi2 < b.chi2 * (1 - 1e-9)):
                    best[i] = r
    return best


def fit_batch(scene, *, fidelity=None, loss="linear", max_steps=None, progress=None):
    """Fit every profile of a multi-profile Couette scene with one fidelity, in batches.

    ``fidelity = "auto"`` climbs the ladder for the whole batch: the cheaper fidelity is kept when
    the next one differs from it by less than one error bar at every data point of every profile.
    Returns ``(ids, problems, results, requested, chosen, reason, sigmas)``.
    """
    ids, scenes = split_profiles(scene)
    probs = [CouetteProblem(sc) for sc in scenes]
    n_grid = max(p.n_grid for p in probs)
    for p in probs:  # one static grid: one compile for the whole table
        if p.wall is None:
            p.n_grid = n_grid
    sig = [_scale_errors(p, loss, max_steps, p.notes) for p in probs]
    requested = fidelity or scene.raw.get("fidelity", "auto")
    if not probs[0].has_v:
        requested_list = ["one_sided"]
    elif requested != "auto":
        requested_list = [requested]
    else:
        requested_list = list(FIDELITY_ORDER)
    specs = [p.specs for p in probs]
    chosen, results, reasons = None, None, []
    for i, fid in enumerate(requested_list):
        try:
            cur = _batch_fit(probs, fid, specs, sig, loss, max_steps, progress, starts=results is None)
        except Exception as exc:  # noqa: BLE001 - a fidelity that cannot be fitted ends the ladder
            reasons.append(f"{fid} could not be fitted ({exc})")
            break
        if any(r is None for r in cur):
            reasons.append(f"{fid} could not be fitted for every profile")
            break
        chosen, results = fid, cur
        if len(requested_list) == 1:
            reasons.append("given in the scene" if probs[0].has_v else
                           "density only: phi_n = exp(-n/lam) for every fidelity")
            break
        if i == len(requested_list) - 1:
            reasons.append("coupled is the highest fidelity")
            break
        nxt = requested_list[i + 1]
        text, climb = _ladder_step(fid, nxt, [_max_dev(p, r.values, fid, nxt, *sg)
                                              for p, r, sg in zip(probs, cur, sig)])
        reasons.append(text)
        if not climb:
            break
        specs = [_restart(p.specs, r.values) for p, r in zip(probs, cur)]
    if results is None:
        raise FitError(f"scene {scene.label}: no fidelity could be fitted: " + "; ".join(reasons))
    return ids, probs, results, requested, chosen, "; ".join(reasons), sig


def batch_table(ids, probs, results, fidelity) -> pd.DataFrame:
    rows = []
    for pid, p, r in zip(ids, probs, results):
        row = {"profile_id": str(pid), "n_points": int(r.ndata), "fidelity": fidelity}
        for k in p.specs:
            row[k] = r.values[k]
            row[k + "_err"] = r.stderr[k]
        for k, d in derived(p, r).items():
            row[k] = d["value"]
            row[k + "_err"] = d["stderr"]
        row.update({"chi2": r.chi2, "dof": r.dof, "redchi": r.redchi, "aic": r.aic, "bic": r.bic,
                    "converged": r.converged})
        rows.append(row)
    return pd.DataFrame(rows)


def batch_curves(ids, probs, results, fidelity, sigmas_list) -> dict[str, pd.DataFrame]:
    parts: dict[str, list] = {}
    for pid, p, r, (sv, sr) in zip(ids, probs, results, sigmas_list):
        for name, df in curves(p, r.values, fidelity, sv, sr).items():
            parts.setdefault(name, []).append(df.assign(profile_id=str(pid)))
    return {k: pd.concat(v, ignore_index=True) for k, v in parts.items()}


def simulate(scene, values, fidelity):
    prob = CouetteProblem(scene)
    return prob, curves(prob, values, fidelity, getattr(prob, "sv", None), getattr(prob, "sr", None))
