"""Incline scenes: flow rule, h_stop/h_start curves and Bagnold profiles (physics.md §2).

Tables and the parameters they bring (family F = ``xi_family``: rational mu_1, mu_2, L;
exponential mu_1, mu_2, A; power mu_0, xi_0, nu):

============  ===================================================================
flow          beta + F's parameters: Fr(u, h, theta) = beta h / h_stop(theta)
h_stop        F's parameters
h_start       F's parameters with the suffix ``_start`` (the onset branch)
profile       per profile: ``amplitude`` (and ``v_slip`` with options.base_slip)
============  ===================================================================

A flow table alone constrains beta only through beta/L (beta/A, beta/xi_0): with no h_stop
table the length parameter must be fixed (``vary = false``), otherwise it is an error (a flat
direction is not a fit). Rows of a flow table with u <= 0 are runs that stopped (h below
h_stop(theta)): they are not flowing points of the flow rule; they are counted, and whether the
fitted h_stop(theta) lies above their h is recorded.

Profiles: ``v(z) = v_slip + velocity(z, h, theta, xi=1, amplitude)`` (Bagnold, granjax.incline),
so the coherence length with unit amplitude is ``xi = 1/amplitude`` (reported as derived). Every
profile of a table is fitted in one vmapped batch (padded to a common length).
"""

from __future__ import annotations

import functools
import math

import jax.numpy as jnp
import numpy as np
import pandas as pd

from .. import incline
from .._errors import DataError
from ._engine import ParamSpec, check_params, run_batch, run_fit
from ._load import Problems, sigmas

FAMILIES = ("rational", "exponential", "power")
LENGTH_PARAM = {"rational": "L", "exponential": "A", "power": "xi_0"}
THRESH = {"rational": "mu_1", "exponential": "mu_1", "power": "mu_0"}


def family_names(family):
    return tuple(incline.FAMILY_PARAMETERS[family])


# --------------------------------------------------------------------------------------------
# global fit: flow + h_stop + h_start


def _global_res(values, flow, hstop, hstart, *, family, convention, g):
    names = family_names(family)
    fam = {k: values[k] for k in names if k in values}
    parts = []
    if flow is not None:
        th, h, u, su = flow
        parts.append(incline.collapse_residuals({"beta": values["beta"], **fam}, th, h, u, su,
                                                family=family, g=g, convention=convention))
    if hstop is not None:
        th, hs, se = hstop
        parts.append(incline.h_stop_residuals(fam, th, hs, se, family=family))
    if hstart is not None:
        th, hs, se = hstart
        st = {k: values[k + "_start"] for k in names}
        parts.append((hs - incline.h_start(th, family=family, **st)) / se)
    r = jnp.concatenate(parts)
    return jnp.where(jnp.isfinite(r), r, 1.0e6)


@functools.lru_cache(maxsize=None)
def global_fn(family, convention, g):
    return functools.partial(_global_res, family=family, convention=convention, g=g)


class InclineProblem:
    def __init__(self, scene, family=None):
        self.scene = scene
        t = scene.tables
        self.family = family or scene.raw.get("xi_family", "rational")
        self.convention = scene.raw.get("froude", "gh")
        self.angle_factor = scene.raw.get("angle_factor", "sqrt_sin")
        self.g = scene.units.get("g_eff")
        self.notes: list[str] = []
        self.error_rules: dict = {}
        self.has_global = any(k in t for k in ("flow", "h_stop", "h_start"))
        self.flow = self.hstop = self.hstart = None
        if "flow" in t:
            df = t["flow"].df
            flowing = df["u"] > 0
            self.stopped = df[~flowing]
            df = df[flowing]
            if len(df) < 1:
                raise DataError(f"Invalid input in scene {scene.label}: table 'flow' has no "
                                "flowing row (u > 0); a flow rule needs at least one.")
            th = np.radians(df["theta_deg"].to_numpy(float))
            u = df["u"].to_numpy(float)
            su, self.error_rules["flow"] = sigmas(t["flow"], u) if "u_err" in df else _sig(t["flow"], u)
            self.flow = (th, df["h"].to_numpy(float), u, su)
            self.flow_df = df
            if len(self.stopped):
                self.notes.append(f"flow: {len(self.stopped)} run(s) with u <= 0 (stopped) are not "
                                  "points of the flow rule; see tables.flow.stopped_runs")
        if "h_stop" in t:
            df = t["h_stop"].df
            v = df["h_stop"].to_numpy(float)
            se, self.error_rules["h_stop"] = sigmas(t["h_stop"], v)
            self.hstop = (np.radians(df["theta_deg"].to_numpy(float)), v, se)
        if "h_start" in t:
            df = t["h_start"].df
            v = df["h_start"].to_numpy(float)
            se, self.error_rules["h_start"] = sigmas(t["h_start"], v)
            self.hstart = (np.radians(df["theta_deg"].to_numpy(float)), v, se)
        self.specs = self._specs() if self.has_global else {}
        self.profiles = ProfileProblem(scene) if "profile" in t else None

    # -- parameters -------------------------------------------------------------------------
    def _defaults(self):
        d: dict[str, ParamSpec] = {}
        fam = self.family
        names = family_names(fam)
        tans_all = []
        for part in (self.flow, self.hstop, self.hstart):
            if part is not None:
                tans_all.append(np.tan(part[0]))
        tmin = min(float(np.min(x)) for x in tans_all)
        tmax = max(float(np.max(x)) for x in tans_all)
        lengths = [float(np.median(p[1])) for p in (self.hstop, self.hstart) if p is not None]
        length0 = lengths[0] if lengths else 1.0

        def fam_specs(tmin_, tmax_, length, suffix=""):
            out = {}
            span = max(tmax_ - tmin_, 0.05)
            lo_mu = max(0.0, tmin_ - 5 * span)
            if fam in ("rational", "exponential"):
                out["mu_1" + suffix] = ParamSpec(max(lo_mu + 1e-3, tmin_ - 0.3 * span), lo_mu, tmin_ - 1e-4,
                                                 doc="tan of the angle where h_stop diverges")
                out["mu_2" + suffix] = ParamSpec(tmax_ + 0.5 * span, tmax_ + 1e-4, tmax_ + 20 * span + 1.0,
                                                 doc="tan of the angle where h_stop vanishes")
                lp = LENGTH_PARAM[fam]
                out[lp + suffix] = ParamSpec(length * (0.5 if fam == "rational" else 0.7), length * 1e-4,
                                             length * 1e4, unit=self.scene.units["length"],
                                             doc="h_stop length scale")
            else:
                out["mu_0" + suffix] = ParamSpec(max(lo_mu + 1e-3, tmin_ - 0.3 * span), lo_mu, tmin_ - 1e-4,
                                                 doc="tan of the jamming angle (xi diverges)")
                out["xi_0" + suffix] = ParamSpec(length * 0.3 * span, length * 1e-6, length * 1e4,
                                                 unit=self.scene.units["length"], doc="xi prefactor")
                out["nu" + suffix] = ParamSpec(1.0, 0.05, 5.0, doc="divergence exponent")
            return out

        if self.flow is not None or self.hstop is not None:
            parts = [p for p in (self.flow, self.hstop) if p is not None]
            t1 = min(float(np.min(np.tan(p[0]))) for p in parts)
            t2 = max(float(np.max(np.tan(p[0]))) for p in parts)
            d.update(fam_specs(t1, t2, length0))
        if self.flow is not None:
            d["beta"] = ParamSpec(0.2, 1e-4, 100.0, doc="flow-rule slope: Fr = beta h / h_stop")
        if self.hstart is not None:
            th = np.tan(self.hstart[0])
            d.update(fam_specs(float(th.min()), float(th.max()), float(np.median(self.hstart[1])), "_start"))
        del tmin, tmax, names
        return d

    def _specs(self):
        d = self._defaults()
        probs = Problems(f"scene {self.scene.label}")
        for name, given in self.scene.parameters.items():
            if name in ("amplitude", "v_slip") and self.profiles is not None:
                continue
            if name not in d:
                have = ", ".join(t for t in self.scene.tables)
                probs.add(f"key parameters.{name}: no table of this scene constrains {name!r} (with "
                          f"{have} data and xi_family = {self.family!r} the parameters are "
                          f"{', '.join(list(d) + (['amplitude', 'v_slip'] if self.profiles is not None else []))})")
                continue
            spec = d[name]
            if isinstance(given, dict):
                spec = ParamSpec(float(given["value"]), given.get("min", spec.min), given.get("max", spec.max),
                                 bool(given.get("vary", True)), spec.unit, spec.doc)
            else:
                spec = ParamSpec(float(given), spec.min, spec.max, True, spec.unit, spec.doc)
            d[name] = spec
        if self.flow is not None and self.hstop is None:
            lp = LENGTH_PARAM[self.family]
            if d[lp].vary:
                probs.add(f"key parameters.{lp}: a flow table without an h_stop table constrains only "
                          f"beta/{lp}, not beta and {lp} separately; fix {lp} (e.g. {lp} = {{ value = 1.0, "
                          "vary = false }) or add an h_stop table")
        n_points = sum(len(p[0]) for p in (self.flow, self.hstop, self.hstart) if p is not None)
        check_params(d, self.scene.label, probs, n_points=n_points,
                     points_of=" (flow, h_stop, h_start)")
        probs.raise_if_any()
        return d

    def args(self, scale=None):
        scale = scale or {}
        j = lambda *xs: tuple(jnp.asarray(x) for x in xs)  # noqa: E731
        flow = hstop = hstart = None
        if self.flow is not None:
            th, h, u, su = self.flow
            flow = j(th, h, u, su * scale.get("flow", 1.0))
        if self.hstop is not None:
            th, v, se = self.hstop
            hstop = j(th, v, se * scale.get("h_stop", 1.0))
        if self.hstart is not None:
            th, v, se = self.hstart
            hstart = j(th, v, se * scale.get("h_start", 1.0))
        return (flow, hstop, hstart)

    def fn(self):
        return global_fn(self.family, self.convention, float(self.g) if self.g is not None else 1.0)


def _sig(table, u):
    return sigmas(table, u)


def _scaled_fit(prob: InclineProblem, loss, max_steps):
    """Per-table error scales (tables without error columns), then the joint fit."""
    scale = {}
    parts = {"flow": 0, "h_stop": 1, "h_start": 2}
    present = [k for k in parts if getattr(prob, k.replace("_", "")) is not None]
    for name in present:
        rule = prob.error_rules[name]
        if rule["absolute_sigma"]:
            continue
        if len(present) == 1:
            break  # one table: the joint fit below is that table's own fit
        # the table's own parameters
        names = family_names(prob.family)
        if name == "flow":
            sub = ["beta", *names]
        elif name == "h_stop":
            sub = list(names)
        else:
            sub = [k + "_start" for k in names]
        specs = {k: prob.specs[k] for k in sub}
        if name == "flow" and prob.hstop is not None:
            specs[LENGTH_PARAM[prob.family]] = ParamSpec(specs[LENGTH_PARAM[prob.family]].value, None, None, False)
        args = list(prob.args(scale))
        for other in parts:
            if other != name:
                args[parts[other]] = None
        npts = len(getattr(prob, name.replace("_", ""))[0])
        if npts <= sum(s.vary for s in specs.values()):
            continue
        res = run_fit(prob.fn(), specs, tuple(args), absolute_sigma=True, loss=loss, max_steps=max_steps)
        s = math.sqrt(res.redchi) if res.dof > 0 and math.isfinite(res.redchi) and res.redchi > 0 else 1.0
        scale[name] = s
        rule["scale"] = s
        rule["rule"] += f"; scaled by {s:.4g} so that the {name} table alone fits with chi2/dof = 1"
    single_model = len(present) == 1 and not prob.error_rules[present[0]]["absolute_sigma"]
    res = run_fit(prob.fn(), prob.specs, prob.args(scale), absolute_sigma=not single_model, loss=loss,
                  max_steps=max_steps)
    return res, scale


def fit_global(prob: InclineProblem, loss="linear", max_steps=None):
    return _scaled_fit(prob, loss, max_steps)


def global_derived(prob, res):
    out = {}
    fam = prob.family
    names = family_names(fam)
    thr = THRESH[fam]
    v, e = res.derive(lambda p: jnp.degrees(jnp.arctan(p[thr])))
    out["theta_" + ("1" if thr == "mu_1" else "0") + "_deg"] = {"value": v, "stderr": e,
                                                              "doc": f"arctan({thr}) in degrees"}
    if fam != "power":
        v, e = res.derive(lambda p: jnp.degrees(jnp.arctan(p["mu_2"])))
        out["theta_2_deg"] = {"value": v, "stderr": e, "doc": "arctan(mu_2) in degrees"}
    if prob.flow is not None:
        lp = LENGTH_PARAM[fam]
        v, e = res.derive(lambda p: p["beta"] / p[lp])
        out[f"beta_over_{lp}"] = {"value": v, "stderr": e, "doc": f"beta / {lp} (what a flow table alone fixes)"}
    del names
    return out


def stopped_runs(prob, values):
    if prob.flow is None or not len(prob.stopped):
        return []
    fam = {k: values[k] for k in family_names(prob.family)}
    rows = []
    for _, r in prob.stopped.iterrows():
        hs = float(incline.h_stop(np.radians(float(r["theta_deg"])), family=prob.family, **fam))
        rows.append({"row": int(r["_row"]), "theta_deg": float(r["theta_deg"]), "h": float(r["h"]),
                     "h_stop_fitted": hs, "consistent": bool(float(r["h"]) <= hs)})
    return rows


def global_curves(prob, values, scale):
    out = {}
    fam = {k: values[k] for k in family_names(prob.family)}
    ths = [np.degrees(p[0]) for p in (prob.flow, prob.hstop, prob.hstart) if p is not None]
    lo, hi = min(float(t.min()) for t in ths), max(float(t.max()) for t in ths)
    grid = np.linspace(max(0.1, lo - 2.0), min(89.0, hi + 2.0), 201)
    cols = {"theta_deg": grid, "h_stop_model": np.asarray(incline.h_stop(np.radians(grid), family=prob.family, **fam))}
    if prob.hstart is not None:
        st = {k: values[k + "_start"] for k in family_names(prob.family)}
        cols["h_start_model"] = np.asarray(incline.h_start(np.radians(grid), family=prob.family, **st))
    out["model"] = pd.DataFrame(cols)
    if prob.flow is not None:
        th, h, u, su = prob.flow
        g = float(prob.g)
        fr = np.asarray(incline.froude_number(u, h, th, g, prob.convention))
        hs = np.asarray(incline.h_stop(th, family=prob.family, **fam))
        model = values["beta"] * h / hs
        sfr = np.asarray(incline.froude_number(su * scale.get("flow", 1.0), h, th, g, prob.convention))
        out["flow"] = pd.DataFrame({"theta_deg": np.degrees(th), "h": h, "u": u, "Fr": fr,
                                    "Fr_err_used": sfr, "h_over_h_stop": h / hs, "Fr_model": model,
                                    "residual": (fr - model) / sfr})
    if prob.hstop is not None:
        th, v, se = prob.hstop
        m = np.asarray(incline.h_stop(th, family=prob.family, **fam))
        se = se * scale.get("h_stop", 1.0)
        out["h_stop"] = pd.DataFrame({"theta_deg": np.degrees(th), "h_stop": v, "h_stop_err_used": se,
                                      "h_stop_model": m, "residual": (v - m) / se})
    if prob.hstart is not None:
        th, v, se = prob.hstart
        st = {k: values[k + "_start"] for k in family_names(prob.family)}
        m = np.asarray(incline.h_start(th, family=prob.family, **st))
        se = se * scale.get("h_start", 1.0)
        out["h_start"] = pd.DataFrame({"theta_deg": np.degrees(th), "h_start": v, "h_start_err_used": se,
                                       "h_start_model": m, "residual": (v - m) / se})
    return out


# --------------------------------------------------------------------------------------------
# profiles (batched)


def _bagnold(values, z, h, th, *, angle_factor, g):
    v = incline.velocity(z, h=h, theta=th, xi=1.0, amplitude=values["amplitude"],
                         angle_factor=angle_factor, g=g)
    return v + values.get("v_slip", 0.0)


def _profile_res(values, z, v, s, mask, h, th, *, angle_factor, g, model):
    if model == "bagnold":
        m = _bagnold(values, z, h, th, angle_factor=angle_factor, g=g)
    else:  # linear baseline
        m = values.get("v_slip", 0.0) + values["k"] * z
    return jnp.where(mask, (v - m) / s, 0.0)


@functools.lru_cache(maxsize=None)
def profile_fn(angle_factor, g, model):
    return functools.partial(_profile_res, angle_factor=angle_factor, g=g, model=model)


class ProfileProblem:
    def __init__(self, scene):
        t = scene.tables["profile"]
        self.scene = scene
        self.angle_factor = scene.raw.get("angle_factor", "sqrt_sin")
        g = scene.units.get("g_eff")
        self.g = 1.0 if g is None else float(g)
        self.base_slip = bool(scene.options.get("base_slip", False))
        df = t["profile"].df if False else t.df
        self.ids = list(dict.fromkeys(df["profile_id"].tolist()))
        self.groups = [df[df["profile_id"] == pid].sort_values("z") for pid in self.ids]
        probs = Problems(f"scene {scene.label}")
        for pid, gdf in zip(self.ids, self.groups):
            for c in ("theta_deg", "h"):
                if gdf[c].nunique() > 1:
                    probs.add(f"profile {pid!r}: column {c!r} must be constant within a profile "
                              f"(found {gdf[c].nunique()} values)", file=gdf["_file"].iloc[0])
        probs.raise_if_any()
        allv = df["v"].to_numpy(float)
        grp = df["profile_id"].map({p: i for i, p in enumerate(self.ids)}).to_numpy()
        s_all, self.error_rule = sigmas(t, allv, grp)
        df = df.assign(_sigma=s_all)
        self.groups = [df[df["profile_id"] == pid].sort_values("z") for pid in self.ids]
        self.m = max(len(g_) for g_ in self.groups)
        given = dict(scene.parameters)
        for k in list(given):
            if k not in ("amplitude", "v_slip") and not any(x in scene.tables for x in ("flow", "h_stop", "h_start")):
                raise DataError(f"Invalid input in scene {scene.label}: key parameters.{k}: no table of "
                                f"this scene constrains {k!r} (a profile table has the parameters "
                                f"amplitude{' and v_slip' if self.base_slip else ''}).")
        if "v_slip" in given and not self.base_slip:
            raise DataError(f"Invalid input in scene {scene.label}: key parameters.v_slip: the model "
                            "has no base slip unless options.base_slip = true.")
        self.given = {k: given[k] for k in ("amplitude", "v_slip") if k in given}
        n_free = 1 + int(self.base_slip)
        probs = Problems(f"scene {scene.label}")
        for pid, gdf in zip(self.ids, self.groups):
            if len(gdf) <= n_free:
                probs.add(f"profile {pid!r} has {len(gdf)} point(s) inside 0 <= z <= h for {n_free} free "
                          f"parameter(s)", file=gdf["_file"].iloc[0])
        probs.raise_if_any()

    def arrays(self, i):
        g_ = self.groups[i]
        n = len(g_)
        pad = self.m - n
        z = np.concatenate([g_["z"].to_numpy(float), np.zeros(pad)])
        v = np.concatenate([g_["v"].to_numpy(float), np.zeros(pad)])
        s = np.concatenate([g_["_sigma"].to_numpy(float), np.ones(pad)])
        mask = np.concatenate([np.ones(n, bool), np.zeros(pad, bool)])
        return (z, v, s, mask, float(g_["h"].iloc[0]), math.radians(float(g_["theta_deg"].iloc[0])))

    def specs(self, i, model="bagnold"):
        z, v, s, mask, h, th = self.arrays(i)
        vmax = float(np.max(np.abs(v[mask]))) or 1.0
        d = {}
        if model == "bagnold":
            shape = float(np.asarray(incline.velocity(h, h=h, theta=th, xi=1.0, amplitude=1.0,
                                                      angle_factor=self.angle_factor, g=self.g)))
            a0 = max(vmax / shape, 1e-8) if shape > 0 else 1.0
            d["amplitude"] = ParamSpec(a0, 0.0, max(1e3 * a0, 1.0), doc="Bagnold amplitude (xi = 1/amplitude)")
        else:
            d["k"] = ParamSpec(vmax / h, -1e3 * (vmax / h + 1), 1e3 * (vmax / h + 1), doc="linear shear rate")
        if self.base_slip:
            d["v_slip"] = ParamSpec(float(v[0]) if mask[0] else 0.0, -10 * vmax - 1, 10 * vmax + 1,
                                    doc="slip velocity at the base")
        for k, given in self.given.items():
            if model == "bagnold" or k == "v_slip":
                spec = d[k]
                if isinstance(given, dict):
                    d[k] = ParamSpec(float(given["value"]), given.get("min", spec.min), given.get("max", spec.max),
                                     bool(given.get("vary", True)), spec.unit, spec.doc)
                else:
                    d[k] = ParamSpec(float(given), spec.min, spec.max, True, spec.unit, spec.doc)
        return d

    def fit(self, model="bagnold", loss="linear", max_steps=None, progress=None):
        specs = [self.specs(i, model) for i in range(len(self.ids))]
        probs = Problems(f"scene {self.scene.label}")
        check_params(specs[0] if self.given else {}, self.scene.label, probs)
        probs.raise_if_any()
        args = [tuple(jnp.asarray(a) for a in self.arrays(i)) for i in range(len(self.ids))]
        absolute = bool(self.error_rule["absolute_sigma"])
        return run_batch(profile_fn(self.angle_factor, self.g, model), specs, args, absolute_sigma=absolute,
                         loss=loss, max_steps=max_steps, progress=progress,
                         desc=f"{len(self.ids)} profiles ({model})")

    def table(self, results):
        rows = []
        for pid, gdf, r in zip(self.ids, self.groups, results):
            row = {"profile_id": str(pid), "theta_deg": float(gdf["theta_deg"].iloc[0]),
                   "h": float(gdf["h"].iloc[0]), "n_points": int(len(gdf))}
            for k in r.values:
                row[k] = r.values[k]
                row[k + "_err"] = r.stderr[k]
            if "amplitude" in r.values:
                a, ea = r.values["amplitude"], r.stderr["amplitude"]
                row["xi"] = 1.0 / a if a > 0 else math.inf
                row["xi_err"] = ea / a ** 2 if a > 0 else math.nan
            row.update({"chi2": r.chi2, "dof": r.dof, "redchi": r.redchi, "aic": r.aic, "bic": r.bic,
                        "converged": r.converged})
            rows.append(row)
        return pd.DataFrame(rows)

    def curves(self, results, model="bagnold"):
        frames = []
        for i, (pid, gdf, r) in enumerate(zip(self.ids, self.groups, results)):
            z, v, s, mask, h, th = self.arrays(i)
            zz = z[mask]
            vals = {k: jnp.asarray(x) for k, x in r.values.items()}
            if model == "bagnold":
                m = np.asarray(_bagnold(vals, jnp.asarray(zz), h, th, angle_factor=self.angle_factor, g=self.g))
            else:
                m = float(r.values.get("v_slip", 0.0)) + r.values["k"] * zz
            frames.append(pd.DataFrame({"profile_id": str(pid), "theta_deg": math.degrees(th), "h": h,
                                        "z": zz, "v": v[mask], "v_err_used": s[mask],
                                        "v_model": m, "residual": (v[mask] - m) / s[mask]}))
        return pd.concat(frames, ignore_index=True)
