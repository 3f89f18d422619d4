r"""Incline scenes: flow rule, h_stop/h_start curves and Bagnold profiles (docs/physics.md §2).

Tables and the parameters they bring (family F = ``xi_family``: rational mu_1, mu_2, L;
exponential mu_1, mu_2, A; power mu_0, xi_0, nu):

============  =====================================================================
flow          beta + F's parameters: Fr(u, h, theta) = beta h / h_stop(theta)
h_stop        F's parameters
h_start       F's parameters with the suffix ``_start`` (the onset branch)
profile       one coherence length ``xi[theta]`` per distinct angle (``profile_xi =
              "per_angle"``), and ``v_slip[profile]`` per profile with options.base_slip
============  =====================================================================

**The flow rule respects its cutoff.** Fr = beta h / h_stop(theta) holds for h > h_stop only: a
run that kept flowing says h_stop(theta) < h, a run that stopped (u <= 0) says h <= h_start(theta)
(h_stop where no h_start branch is fitted). The fit honours these as constraints: each run adds
a one-sided penalty row ``w max(0, ln(h_stop(theta)/h) + delta)`` (resp. ``ln(h/h_start)``) with
``w = 1e4`` and the margin ``delta = 1e-5``, zero wherever the run is reconciled, so the optimum
is the best fit *within* the region where the law with its cutoff describes every run; the
chi-square reported is that of the law with its cutoff (:func:`granjax.incline.froude`), and
result.json lists the constraints that are active at the optimum and any run the fitted law
still cannot reconcile. A flow table alone fixes beta only through beta/L (beta/A, beta/xi_0):
its length parameter must then be fixed (a flat direction is not a fit), and the runs bound the
scale of h_stop (reported as ``cutoff.scale_bracket``).

Profiles: ``v(z) = v_slip + (2/3) F(theta) sqrt(g) (h^{3/2} - (h - z)^{3/2}) / xi`` (velip;
the packing factor absorbed in xi), with xi shared by the profiles of one angle, so that one fit
tests xi(tan theta) across thicknesses.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ...._errors import DataError
from ...._text import safe
from ..._result import Settings
from ..._spec import Block, ParamSpec, sigmas

FAMILIES = ("rational", "exponential", "power")
LENGTH_PARAM = {"rational": "L", "exponential": "A", "power": "xi_0"}
THRESHOLD = {"rational": "mu_1", "exponential": "mu_1", "power": "mu_0"}
PENALTY_WEIGHT = 1.0e4
PENALTY_MARGIN = 1.0e-5
_BIG_LOG = 50.0


def family_names(family) -> tuple:
    return {"rational": ("mu_1", "mu_2", "L"), "exponential": ("mu_1", "mu_2", "A"),
            "power": ("mu_0", "xi_0", "nu")}[family]


def angle_label(theta_deg: float) -> str:
    return f"{float(theta_deg):g}"


@dataclasses.dataclass(frozen=True)
class InclineModel:
    """Static configuration of one incline fit (hashable: it keys the compiled programs)."""

    family: str
    convention: str
    g: float
    angle_factor: str
    tables: tuple
    flow_rule: str = "proportional"
    h_start_law: str = "free"
    profile_xi: str = "per_angle"
    angles: tuple = ()  # distinct profile angles (labels), per_angle xi
    profiles: tuple = ()  # profile ids
    base_slip: bool = False
    cutoff: bool = False
    bead_diameter: float | None = 1.0
    solid_fraction: float = 0.6
    penalty_weight: float = PENALTY_WEIGHT  # w of the cutoff rows (the posterior softens it)

    @property
    def has_family(self) -> bool:
        return any(t in self.tables for t in ("flow", "h_stop", "h_start"))

    @property
    def has_beta(self) -> bool:
        return "flow" in self.tables or ("profile" in self.tables and self.profile_xi == "tied")

    @property
    def names(self) -> tuple:
        names = []
        if self.has_family:
            names += list(family_names(self.family))
        if self.has_beta:
            names.append("beta")
            if self.flow_rule == "offset":
                names.append("Gamma")
        if "h_start" in self.tables:
            names += ["mu_3"] if self.h_start_law == "tied" else [k + "_start" for k in family_names(self.family)]
        if "profile" in self.tables:
            if self.profile_xi == "per_angle":
                names += [f"xi[{a}]" for a in self.angles]
            if self.base_slip:
                names += [f"v_slip[{p}]" for p in self.profiles]
        return tuple(names)

    # -- model pieces (pure jnp) ------------------------------------------------------------
    def _fam(self, values, suffix=""):
        return {k: values[k + suffix] for k in family_names(self.family)}

    def h_stop(self, values, theta):
        from .... import incline

        return incline.h_stop(theta, family=self.family, **self._fam(values))

    def h_start(self, values, theta):
        """The onset branch: its own parameters (free), or tied to h_stop by mu_3
        (:func:`granjax.incline.h_start_tied`, Pouliquen & Forterre 2002)."""
        from .... import incline

        if self.h_start_law == "tied":
            return incline.h_start_tied(theta, family=self.family, mu_3=values["mu_3"], **self._fam(values))
        return incline.h_start(theta, family=self.family, **self._fam(values, "_start"))

    def _c(self, theta):
        import jax.numpy as jnp

        return jnp.cos(theta) if self.convention == "gh_cos" else jnp.ones_like(theta)

    def _gamma(self, values):
        return values["Gamma"] if self.flow_rule == "offset" else 0.0

    def flow_line(self, values, theta, h):
        """beta h / h_stop(theta) - Gamma without the cutoff (the smooth objective of the fit;
        :func:`granjax.incline.collapse`), and h_stop there."""
        import jax.numpy as jnp

        from .... import incline

        line = incline.collapse(theta, h, jnp.zeros_like(h), family=self.family, g=1.0,
                                convention=self.convention, beta=values["beta"], Gamma=self._gamma(values),
                                **self._fam(values)).model
        return line, self.h_stop(values, theta)

    def froude(self, values, theta, h):
        """The flow rule with its cutoff, :func:`granjax.incline.froude`: 0 where h <= h_stop."""
        from .... import incline

        return incline.froude(h, theta, beta=values["beta"], family=self.family, Gamma=self._gamma(values),
                              **self._fam(values))

    def _factor(self, theta):
        import jax.numpy as jnp

        from .... import incline

        s = jnp.sin(theta)
        return incline.ANGLE_FACTORS[self.angle_factor](jnp.where(s > 0, s, 1.0))

    def bagnold_shape(self, theta, h, z):
        """(2/3) F(theta) sqrt(g) (h^{3/2} - (h - z)^{3/2}) (xi = 1), velip."""
        import jax.numpy as jnp

        rest = jnp.clip(h - z, 0.0, None)
        rest_safe = jnp.where(rest > 0, rest, 1.0)
        pow_rest = jnp.where(rest > 0, rest_safe * jnp.sqrt(rest_safe), 0.0)
        return (2.0 / 3.0) * self._factor(theta) * math.sqrt(self.g) * (h * jnp.sqrt(h) - pow_rest)

    def profile_xi_at(self, values, x):
        import jax.numpy as jnp

        from .... import incline

        if self.profile_xi == "tied":
            return incline.tied_xi(x["h"], x["theta"], beta=values["beta"], family=self.family,
                                   Gamma=self._gamma(values), angle_factor=self.angle_factor,
                                   convention=self.convention, **self._fam(values))
        return jnp.stack([values[f"xi[{a}]"] for a in self.angles])[x["angle"]]

    def profile_v(self, values, x):
        """per_angle: the Bagnold profile with the angle's xi (no cut at h > xi: a fitted xi
        absorbs the packing factor and may exceed h); tied: :func:`granjax.incline.tied_velocity`,
        the profile whose depth average is the flow rule's Froude number (no free amplitude)."""
        import jax.numpy as jnp

        from .... import incline

        if self.profile_xi == "tied":
            v = incline.tied_velocity(x["z"], h=x["h"], theta=x["theta"], beta=values["beta"], family=self.family,
                                      Gamma=self._gamma(values), convention=self.convention, g=self.g,
                                      **self._fam(values))
        else:
            xi = self.profile_xi_at(values, x)
            v = self.bagnold_shape(x["theta"], x["h"], x["z"]) / xi
        if self.base_slip:
            v = v + jnp.stack([values[f"v_slip[{p}]"] for p in self.profiles])[x["profile"]]
        return v

    def constraint_logs(self, values, c):
        """``g`` of every run: ln(h_stop/h) for a flowing layer (g < 0 wanted), ln(h/h_x) for a
        stopped one (h_x = h_start where the branch is fitted, else h_stop)."""
        import jax.numpy as jnp

        theta, h, flowing = c["theta"], c["h"], c["flowing"]
        hs = self.h_stop(values, theta)
        hx = self.h_start(values, theta) if "h_start" in self.tables else hs

        def log_ratio(num, den):
            ok = jnp.isfinite(num) & jnp.isfinite(den) & (num > 0) & (den > 0)
            r = jnp.log(jnp.where(ok, num, 1.0)) - jnp.log(jnp.where(ok, den, 1.0))
            big = jnp.where(~jnp.isfinite(num) | (den <= 0), _BIG_LOG, -_BIG_LOG)
            return jnp.where(ok, r, big)

        return jnp.where(flowing, log_ratio(hs, h), log_ratio(h, hx))

    def predict(self, values, x, constraints=None):
        import jax.numpy as jnp

        out = {}
        if "flow" in self.tables:
            out["flow"] = self.flow_line(values, x["flow"]["theta"], x["flow"]["h"])[0]
        if "h_stop" in self.tables:
            out["h_stop"] = self.h_stop(values, x["h_stop"]["theta"])
        if "h_start" in self.tables:
            out["h_start"] = self.h_start(values, x["h_start"]["theta"])
        if "profile" in self.tables:
            out["profile"] = self.profile_v(values, x["profile"])
        penalty = None
        if self.cutoff and constraints is not None:
            g = self.constraint_logs(values, constraints)
            penalty = jnp.where(constraints["mask"],
                                self.penalty_weight * jnp.maximum(g + PENALTY_MARGIN, 0.0), 0.0)
        return out, jnp.asarray(True), penalty

    def quantities(self, values, x, grid, constraints=None):
        import jax.numpy as jnp

        out = {}
        if "flow" in self.tables:
            th, h = x["flow"]["theta"], x["flow"]["h"]
            out["pred/flow"] = self.froude(values, th, h)  # the law with its cutoff
        if self.has_family:
            out["curve/h_stop_model"] = self.h_stop(values, grid["theta"])
            thr = THRESHOLD[self.family]
            out["derived/theta_" + ("1" if thr == "mu_1" else "0") + "_deg"] = jnp.degrees(jnp.arctan(values[thr]))
            if self.family != "power":
                out["derived/theta_2_deg"] = jnp.degrees(jnp.arctan(values["mu_2"]))
        if self.has_beta:
            lp = LENGTH_PARAM[self.family]
            out[f"derived/beta_over_{lp}"] = values["beta"] / values[lp]
            if (self.family == "rational" and self.convention == "gh_cos" and self.flow_rule == "proportional"
                    and self.bead_diameter is not None):
                from .... import incline

                out["derived/I_0"] = incline.i0_from_flow_rule(values["beta"], values["L"], d=self.bead_diameter,
                                                               solid_fraction=self.solid_fraction)
            if self.flow_rule == "proportional":
                c = self._c(grid["theta"])
                out["curve/xi_law"] = 0.4 * self._factor(grid["theta"]) * out["curve/h_stop_model"] / (
                    values["beta"] * jnp.sqrt(c))
        if "h_stop" in self.tables:
            out["pred/h_stop"] = self.h_stop(values, x["h_stop"]["theta"])
        if "h_start" in self.tables:
            out["pred/h_start"] = self.h_start(values, x["h_start"]["theta"])
            out["curve/h_start_model"] = self.h_start(values, grid["theta"])
            if self.h_start_law == "tied":
                out["derived/theta_3_deg"] = jnp.degrees(jnp.arctan(values["mu_3"]))
        if "profile" in self.tables:
            out["pred/profile"] = self.profile_v(values, x["profile"])
            out["curve/v_model"] = self.profile_v(values, grid["profile"])
            out["profile/xi"] = self.profile_xi_at(values, grid["profiles"])
            if self.has_beta and self.flow_rule == "proportional":
                th = grid["angles"]
                out["angle/xi_law"] = 0.4 * self._factor(th) * self.h_stop(values, th) / (
                    values["beta"] * jnp.sqrt(self._c(th)))
            if self.has_beta:
                out["profile/fr_law"] = self.froude(values, grid["profiles"]["theta"], grid["profiles"]["h"])
            if self.has_family:
                out["profile/h_over_h_stop"] = grid["profiles"]["h"] / self.h_stop(values, grid["profiles"]["theta"])
        if self.cutoff and constraints is not None:
            out["constraint/g"] = self.constraint_logs(values, constraints)
        out["exists"] = jnp.asarray(True)
        return out


# --------------------------------------------------------------------------------------------
# data: blocks, constraints, defaults


def mean_over_surface(table) -> float:
    """u_mean / u of a flow table: 1 for depth averages; for surface velocities the depth average
    of the Bagnold profile with a basal slip v_b = slip u_s (docs/physics.md §2),
    v(z) = v_b + (u_s - v_b) (1 - (1 - z/h)^(3/2)) averages to v_b + (3/5)(u_s - v_b), so
    u_mean / u_s = 3/5 + (2/5) slip (3/5 without slip)."""
    if table.velocity != "surface":
        return 1.0
    return 0.6 + 0.4 * float(table.slip or 0.0)


def _extent_rows(table) -> int:
    """The rows of ``table`` before its keep filter (0 where it dropped none): its block is
    padded to their bucket (:class:`~granjax.scene._load.Extent`)."""
    return table.extent.rows if table.extent is not None else 0


def froude_conversion(theta, h, g, convention) -> np.ndarray:
    """1/sqrt(g h c(theta)): multiplies a velocity into a Froude number."""
    c = np.cos(theta) if convention == "gh_cos" else np.ones_like(theta)
    return 1.0 / np.sqrt(g * h * c)


@dataclasses.dataclass(frozen=True)
class InclineData:
    blocks: tuple
    constraints: dict | None  # theta, h, flowing (bool), and where each run comes from
    angles: tuple
    profiles: tuple
    profile_meta: dict  # pid -> (theta_deg, h, n_points)
    tans: np.ndarray  # tan(theta) of flow/h_stop rows and profiles (start hints)
    lengths: np.ndarray  # h_stop values (start hints)
    start_tans: np.ndarray
    start_lengths: np.ndarray
    xi_hints: dict
    slip_hints: dict


def incline_data(scene, convention, g, family_fitted) -> InclineData:
    t = scene.tables
    blocks = []
    c_theta, c_h, c_flowing, c_where = [], [], [], []
    tans, lengths, start_tans, start_lengths = [], [], [], []
    if "flow" in t:
        ft = t["flow"]
        u = ft.columns["u"]
        flowing = u > 0
        if not flowing.any():
            raise DataError(f"Invalid input in scene {scene.label}: table 'flow' has no flowing row "
                            "(u > 0); a flow rule needs at least one (stopped runs only bound h_stop).")
        rows = np.flatnonzero(flowing)
        th = np.radians(ft.columns["theta_deg"][rows])
        h = ft.columns["h"][rows]
        sig_u, rule = sigmas(ft, rows, scale_errors=bool(scene.options.get("scale_errors", False)))
        # surface velocities: the flow rule is fitted to the depth average of the Bagnold profile,
        # (3/5 + 2/5 slip) u_surface (physics.md §2)
        conv = froude_conversion(th, h, g, convention) * mean_over_surface(ft)
        fr = u[rows] * conv
        med = float(np.median(fr))
        if med > 100 or med < 1e-4:
            raise DataError(
                f"Invalid input in scene {scene.label}: table 'flow' gives Froude numbers around {med:.3g} "
                f"(u / sqrt(g h{' cos theta' if convention == 'gh_cos' else ''}) with g = {g:g} in the data's "
                "units), where granular flows have Fr ~ 0.01 to 10: check units.length, units.velocity "
                "and units.g.")
        blocks.append(Block("flow", {"theta": th, "h": h}, fr, sig_u * conv, not rule.absolute_sigma,
                            rule, rows, pad_to=_extent_rows(ft)))
        tans.append(np.tan(th))
        c_theta.append(np.radians(ft.columns["theta_deg"]))
        c_h.append(ft.columns["h"])
        c_flowing.append(flowing)
        c_where += [("flow", i) for i in range(ft.n_rows)]
    for name in ("h_stop", "h_start"):
        if name in t:
            tb = t[name]
            sig, rule = sigmas(tb, scale_errors=bool(scene.options.get("scale_errors", False)))
            th = np.radians(tb.columns["theta_deg"])
            y = tb.columns[name]
            blocks.append(Block(name, {"theta": th}, y, sig, not rule.absolute_sigma, rule,
                                np.arange(tb.n_rows), pad_to=_extent_rows(tb)))
            (tans if name == "h_stop" else start_tans).append(np.tan(th))
            (lengths if name == "h_stop" else start_lengths).append(y)
    angles, profiles, meta, xi_hints, slip_hints = (), (), {}, {}, {}
    if "profile" in t:
        pt = t["profile"]
        profiles = tuple(pt.ids)
        angles = tuple(sorted({angle_label(a) for a in pt.columns["theta_deg"]}, key=float))
        a_index = {a: i for i, a in enumerate(angles)}
        p_index = {p: i for i, p in enumerate(profiles)}
        sig, rule = sigmas(pt, scale_errors=bool(scene.options.get("scale_errors", False)))
        th = np.radians(pt.columns["theta_deg"])
        x = {"theta": th, "h": pt.columns["h"], "z": pt.columns["z"],
             "angle": np.array([a_index[angle_label(a)] for a in pt.columns["theta_deg"]], dtype=np.int32),
             "profile": np.array([p_index[p] for p in pt.profile_id], dtype=np.int32)}
        blocks.append(Block("profile", x, pt.columns["v"], sig, not rule.absolute_sigma, rule,
                            np.arange(pt.n_rows), pad_to=_extent_rows(pt)))
        for p in profiles:
            idx = pt.groups[p]
            meta[p] = (float(pt.columns["theta_deg"][idx[0]]), float(pt.columns["h"][idx[0]]), len(idx))
            slip_hints[p] = float(pt.columns["v"][idx[np.argmin(pt.columns["z"][idx])]])
            if family_fitted:
                c_theta.append(np.radians([meta[p][0]]))
                c_h.append(np.array([meta[p][1]]))
                c_flowing.append(np.array([True]))
                c_where.append(("profile", p))
        for a in angles:
            idx = np.flatnonzero(x["angle"] == a_index[a])
            vmax = float(np.max(np.abs(pt.columns["v"][idx]))) or 1.0
            h = float(np.max(pt.columns["h"][idx]))
            shape = (2.0 / 3.0) * math.sqrt(g) * h ** 1.5 * math.sqrt(math.sin(math.radians(float(a))))
            xi_hints[a] = float(max(shape / vmax, 1e-8 * h))
        tans.append(np.tan(np.radians([meta[p][0] for p in profiles])))
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
    constraints = None
    if c_h and family_fitted:
        constraints = {"theta": cat(c_theta), "h": cat(c_h), "flowing": cat(c_flowing).astype(bool),
                       "where": tuple(c_where),
                       "pad_to": len(c_where) + (_extent_rows(t["flow"]) - t["flow"].n_rows if "flow" in t else 0)}
    return InclineData(tuple(blocks), constraints, angles, profiles, meta, cat(tans), cat(lengths),
                       cat(start_tans), cat(start_lengths), xi_hints, slip_hints)


def _family_specs(family, tans, lengths, unit, suffix="") -> dict:
    tmin, tmax = float(np.min(tans)), float(np.max(tans))
    span = max(tmax - tmin, 0.05)
    length = float(np.median(lengths)) if len(lengths) else 1.0
    d = {}
    mu_lo = min(max(1e-3, tmin - 0.3 * span), 0.999 * tmin)
    if family in ("rational", "exponential"):
        d["mu_1"] = ParamSpec("mu_1" + suffix, mu_lo, 0.0, 10.0, doc="tan of the angle where h_stop diverges")
        d["mu_2"] = ParamSpec("mu_2" + suffix, tmax + 0.5 * span, 0.0, 10.0,
                              doc="tan of the angle where h_stop vanishes")
        lp = LENGTH_PARAM[family]
        d[lp] = ParamSpec(lp + suffix, length * (0.5 if family == "rational" else 0.7), 0.0, None, unit=unit,
                          doc="h_stop length scale")
    else:
        d["mu_0"] = ParamSpec("mu_0" + suffix, mu_lo, 0.0, 10.0, doc="tan of the jamming angle (xi diverges)")
        d["xi_0"] = ParamSpec("xi_0" + suffix, length * 0.3 * span, 0.0, None, unit=unit, doc="xi prefactor")
        d["nu"] = ParamSpec("nu" + suffix, 1.0, 0.05, 5.0, doc="divergence exponent")
    return {v.name: v for v in d.values()}


def default_parameters(data: InclineData, model: InclineModel, units) -> dict:
    unit = units["length"]
    d = {}
    if model.has_family:
        tans = data.tans if len(data.tans) else data.start_tans
        d.update(_family_specs(model.family, tans, data.lengths, unit))
    if model.has_beta:
        d["beta"] = ParamSpec("beta", 0.2, 0.0, None, doc="flow-rule slope: Fr = beta h / h_stop")
        if model.flow_rule == "offset":
            d["Gamma"] = ParamSpec("Gamma", 0.0, None, None, doc="flow-rule offset: Fr = beta h / h_stop - Gamma")
    if "h_start" in model.tables:
        if model.h_start_law == "tied":
            thr = THRESHOLD[model.family]
            shift = float(np.median(data.start_tans)) - (float(np.median(data.tans)) if len(data.tans) else 0.0)
            d["mu_3"] = ParamSpec("mu_3", float(np.clip(d[thr].value + max(shift, 0.01), 0.0, 10.0)), 0.0, 10.0,
                                  doc="tan(delta_3): h_start's threshold, mu_start(h) = mu_stop(h) + mu_3 - mu_1")
        else:
            d.update(_family_specs(model.family, data.start_tans, data.start_lengths, unit, "_start"))
    if "profile" in model.tables:
        if model.profile_xi == "per_angle":
            for a in data.angles:
                d[f"xi[{a}]"] = ParamSpec(f"xi[{a}]", data.xi_hints[a], 0.0, None, unit=unit,
                                          doc=f"coherence length xi at theta = {a} deg (velip)")
        if model.base_slip:
            for p in data.profiles:
                d[f"v_slip[{p}]"] = ParamSpec(f"v_slip[{p}]", data.slip_hints[p], None, None,
                                              unit=units.get("velocity", ""), doc="slip velocity at the base")
    return d


def starts(specs: dict, family) -> list[dict]:
    """The given start, and the threshold moved closer to and further from the data."""
    out = [specs]
    thr = THRESHOLD[family]
    if thr in specs and specs[thr].vary:
        for f in (0.5, 0.9):
            new = dict(specs)
            new[thr] = specs[thr].with_value(specs[thr].value * f)
            out.append(new)
    return out


def grid_for(model: InclineModel, data: InclineData) -> dict:
    ths = [np.degrees(np.arctan(x)) for x in (data.tans, data.start_tans) if len(x)]
    allt = np.concatenate(ths) if ths else np.array([20.0, 30.0])
    lo, hi = float(allt.min()), float(allt.max())
    out = {"theta": np.radians(np.linspace(max(0.1, lo - 2.0), min(89.0, hi + 2.0), 201))}
    if "profile" in model.tables:
        k = 64
        meta = [data.profile_meta[p] for p in data.profiles]
        ang = np.array([data.angles.index(angle_label(m[0])) for m in meta], dtype=np.int32)
        out["profile"] = {"theta": np.repeat(np.radians([m[0] for m in meta]), k),
                          "h": np.repeat([m[1] for m in meta], k),
                          "z": np.concatenate([np.linspace(0.0, m[1], k) for m in meta]),
                          "angle": np.repeat(ang, k), "profile": np.repeat(np.arange(len(meta), dtype=np.int32), k)}
        out["profiles"] = {"theta": np.radians([m[0] for m in meta]), "h": np.array([m[1] for m in meta]),
                           "angle": ang, "profile": np.arange(len(meta), dtype=np.int32)}
        out["angles"] = np.radians([float(a) for a in data.angles])
    return out


# --------------------------------------------------------------------------------------------
# the scene


@dataclasses.dataclass(frozen=True)
class InclinePlan:
    model: InclineModel
    data: InclineData
    specs: dict


def plan(scene, *, family=None, flow_rule=None, profile_xi=None, h_start_law=None) -> InclinePlan:
    """Everything an incline fit needs, checked (the data are read; no JAX)."""
    from ..._spec import merge_parameters

    family = family or scene.setting("xi_family", "rational")
    convention = scene.setting("froude", "gh")
    flow_rule = flow_rule or scene.setting("flow_rule", "proportional")
    profile_xi = profile_xi or scene.setting("profile_xi", "per_angle")
    h_start_law = h_start_law or scene.setting("h_start_law", "free")
    tables = tuple(k for k in ("flow", "h_stop", "h_start", "profile") if k in scene.tables)
    label = scene.label
    if profile_xi == "tied" and not ({"flow", "h_stop"} & set(tables) and "profile" in tables):
        raise DataError(f"Invalid input in scene {label}: key profile_xi: 'tied' takes every profile's xi "
                        "from the flow rule and h_stop law; it needs a profile table and a flow or h_stop table.")
    if h_start_law == "tied" and not ("h_start" in tables and {"flow", "h_stop"} & set(tables)):
        raise DataError(f"Invalid input in scene {label}: key h_start_law: 'tied' shifts the h_stop curve by "
                        "mu_3 - mu_1; it needs an h_start table and an h_stop or flow table.")
    if flow_rule == "offset" and not ("flow" in tables or profile_xi == "tied"):
        raise DataError(f"Invalid input in scene {label}: key flow_rule: the offset rule needs a flow table "
                        "(or profiles tied to the flow rule).")
    g = scene.units.get("g_eff")
    g = 1.0 if g is None else float(g)
    family_fitted = any(t in tables for t in ("flow", "h_stop", "h_start"))
    data = incline_data(scene, convention, g, family_fitted)
    units = scene.units
    bd = 1.0 if units["length"] == "d" else units.get("bead_diameter")
    model = InclineModel(family=family, convention=convention, g=g,
                         angle_factor=scene.setting("angle_factor", "sqrt_sin"), tables=tables,
                         flow_rule=flow_rule, h_start_law=h_start_law, profile_xi=profile_xi,
                         angles=data.angles, profiles=data.profiles,
                         base_slip=bool(scene.options.get("base_slip", False)),
                         cutoff=data.constraints is not None,
                         bead_diameter=None if bd is None else float(bd),
                         solid_fraction=float(scene.options.get("solid_fraction", 0.6)))
    defaults = default_parameters(data, model, units)
    context = f"with {', '.join(tables)} data and xi_family = {family!r}"
    specs = merge_parameters(defaults, scene.parameters, label, context=context,
                             n_points=sum(b.n for b in data.blocks),
                             points_of=f" ({', '.join(tables)})")
    check_length_fixed(specs, model, label)
    return InclinePlan(model, data, specs)


def _problem(scene, p: InclinePlan):
    from ..._driver import Problem

    c = p.data.constraints
    cons = None if c is None else {"theta": c["theta"], "h": c["h"], "flowing": c["flowing"], "pad_to": c["pad_to"]}
    return Problem(scene.label, p.model, p.data.blocks, p.specs, tuple(starts(p.specs, p.model.family)),
                   grid_for(p.model, p.data), constraints=cons)


def fit(scene, p: InclinePlan, opts, progress=None):
    from ..._driver import fit_one

    o = fit_one(_problem(scene, p), opts)
    if _slip_from_profiles(scene, p):
        scene, p, o = _fit_flow_slip(scene, p, o, opts)
    return result(scene, p, o, "fit")


def simulate(scene, p: InclinePlan):
    from ..._driver import evaluate

    o = evaluate(_problem(scene, p), {k: s.value for k, s in p.specs.items()})
    if _slip_from_profiles(scene, p):
        slip = _profile_slip(p, o)
        if slip is not None:
            scene, p = _with_flow_slip(scene, p, slip)
            o = evaluate(_problem(scene, p), {k: s.value for k, s in p.specs.items()})
    return result(scene, p, o, "simulate")


#: refits at most, and the change of the profiles' slip fraction that ends them (_fit_flow_slip;
#: the fits themselves settle it to about 1e-8)
SLIP_ROUNDS, SLIP_TOL = 6, 1e-6


def _slip_from_profiles(scene, p: InclinePlan) -> bool:
    """Surface velocities without a given slip, in a scene whose profiles fit a basal slip."""
    ft = scene.tables.get("flow")
    return (ft is not None and ft.velocity == "surface" and ft.slip is None and p.model.base_slip
            and "profile" in p.model.tables)


def _with_flow_slip(scene, p: InclinePlan, slip: float) -> tuple:
    """The scene and its plan with the flow table's surface velocities converted with ``slip``."""
    tables = dict(scene.tables)
    tables["flow"] = dataclasses.replace(tables["flow"], slip=float(slip), slip_fitted=True)
    scene = dataclasses.replace(scene, tables=tables)
    m = p.model
    return scene, plan(scene, family=m.family, flow_rule=m.flow_rule, profile_xi=m.profile_xi,
                       h_start_law=m.h_start_law)


def _fit_flow_slip(scene, p: InclinePlan, o, opts) -> tuple:
    """The scene's own profile law relates its surface velocities to the depth average
    (docs/physics.md §2): u_mean = (3/5 + 2/5 s) u_surface with s the profiles' fitted slip
    fraction (:func:`_profile_slip`). The flow rule and the profiles share parameters (xi tied,
    mu(I)), so s is refitted until it settles: each round converts the flow table with the last
    fit's s and refits from that fit's values (and from every start of the scene where that fit
    did not converge), at most :data:`SLIP_ROUNDS` rounds, until s moves by less than
    :data:`SLIP_TOL`. A refit without a finite chi2 ends the rounds at the last fit that had one;
    s still moving after the last round gets a note. Returns ``(scene, plan, outcome)``."""
    from ..._driver import fit_one

    used = 0.0
    for _ in range(SLIP_ROUNDS):
        slip = _profile_slip(p, o)
        if slip is None or abs(slip - used) <= SLIP_TOL:
            return scene, p, o
        new_scene, new_p = _with_flow_slip(scene, p, slip)
        start = {k: s.with_value(o.values[k]) for k, s in new_p.specs.items()}
        problem = _problem(new_scene, new_p)
        new_o = fit_one(problem, opts, starts=(start,) if o.converged else (start, *problem.starts))
        if not math.isfinite(new_o.chi2):
            return scene, p, o
        used, (scene, p, o) = slip, (new_scene, new_p, new_o)
    slip = _profile_slip(p, o)
    if slip is not None and abs(slip - used) > SLIP_TOL:
        ft = scene.tables["flow"]
        note = (f"flow: the surface velocities were converted with the profiles' slip fraction {used:.6g} "
                f"of the last of {SLIP_ROUNDS} refits, whose own profiles slip by {slip:.6g}: the flow rule "
                "and the profiles pull the slip apart (give [data.flow] slip)")
        scene = dataclasses.replace(scene, tables={**scene.tables, "flow": dataclasses.replace(
            ft, notes=[*ft.notes, note])})
    return scene, p, o


def _depth_average(z, v, s, h):
    """The measured depth average (1/h) int_0^h v dz of a profile (linear interpolation between
    the points, flat beyond the first and last) and its error: a linear function of v."""
    order = np.argsort(z)
    z, v, s = z[order], v[order], s[order]
    grid = np.linspace(0.0, h, 513)
    basis = np.stack([np.interp(grid, z, np.eye(len(z))[i]) for i in range(len(z))])
    w = np.trapezoid(basis, grid, axis=1) / h
    return float(w @ v), float(np.sqrt(np.sum((w * s) ** 2)))


def _unit(scene, kind):
    u = scene.units
    return {"length": u["length"], "velocity": u.get("velocity", "")}[kind]


def result(scene, p: InclinePlan, o, operation):
    from ... import _build as B
    from ... import _columns as C
    from ..._result import Frame, SceneResult

    m = p.model
    length_unit = _unit(scene, "length")
    derived = {}
    docs = {"theta_1_deg": ("arctan(mu_1): angle where h_stop diverges", "deg"),
            "theta_0_deg": ("arctan(mu_0): jamming angle", "deg"),
            "theta_2_deg": ("arctan(mu_2): angle where h_stop vanishes", "deg"),
            "theta_3_deg": ("arctan(mu_3): h_start's threshold angle delta_3", "deg"),
            f"beta_over_{LENGTH_PARAM[m.family]}": (f"beta / {LENGTH_PARAM[m.family]} (what a flow table alone fixes)",
                                                    f"1/{length_unit}"),
            "I_0": ("mu(I) constant I_0 = 2.5 beta d / (sqrt(phi) L) (rational family, gh_cos; "
                    "docs/physics.md)", "")}
    for name, pair in o.quantities.derived.items():
        doc, unit = docs[name]
        derived[name] = B.quantity(o, pair, name, unit=unit, doc=doc)
    curves = {}
    rad = lambda a: np.degrees(a)  # noqa: E731

    def angle(b):  # the table's own angles (degrees(radians(24)) is 24.000000000000004)
        t = scene.tables[b.table]
        return t.columns[C.THETA_DEG][b.index] if C.THETA_DEG in t.columns else rad(b.x["theta"])
    notes = list(scene.notes)
    for b in o.problem.blocks:
        v, s = o.quantities.pred[b.table]
        sig = o.sigma[b.table]
        if b.table == "flow":
            ft = scene.tables["flow"]
            rows = b.index
            to_mean = mean_over_surface(ft)
            conv = froude_conversion(b.x["theta"], b.x["h"], m.g, m.convention) * to_mean
            hs = np.asarray(_h_stop_np(m, o.values, b.x["theta"]))
            mean = {"u_mean": ft.columns["u"][rows] * to_mean} if ft.velocity == "surface" else {}
            curves["flow"] = Frame({C.THETA_DEG: angle(b), C.H: b.x["h"], C.U: ft.columns["u"][rows],
                                    **mean, C.U_ERR_USED: sig / conv, C.FR: b.y, C.FR_ERR_USED: sig,
                                    C.H_STOP_AT_RUN: hs, C.H_OVER_H_STOP: b.x["h"] / hs, C.FR_MODEL: v,
                                    C.FR_MODEL + "_err": s, C.RESIDUAL: (b.y - v) / sig})
        elif b.table in ("h_stop", "h_start"):
            names = ((C.H_STOP, C.H_STOP_ERR_USED, C.H_STOP_MODEL) if b.table == "h_stop" else
                     (C.H_START, C.H_START_ERR_USED, C.H_START_MODEL))
            curves[b.table] = Frame({C.THETA_DEG: angle(b), names[0]: b.y, names[1]: sig, names[2]: v,
                                     names[2] + "_err": s, C.RESIDUAL: (b.y - v) / sig})
        else:
            pt = scene.tables["profile"]
            curves["profile"] = Frame({C.PROFILE_ID: pt.profile_id, C.THETA_DEG: pt.columns["theta_deg"],
                                       C.H: pt.columns["h"], C.Z: b.x["z"], C.V: b.y, C.V_ERR_USED: sig,
                                       C.V_MODEL: v, C.V_MODEL_ERR: s, C.RESIDUAL: (b.y - v) / sig})
    from ..._build import with_user_columns

    for b in o.problem.blocks:  # the user's own columns of each row beside granjax's
        curves[b.table] = with_user_columns(curves[b.table], scene.tables[b.table], b.index)
    grid = o.problem.grid
    if m.has_family:
        cols = {C.THETA_DEG: rad(grid["theta"])}
        for key, col in (("h_stop_model", C.H_STOP_MODEL), ("h_start_model", C.H_START_MODEL),
                         ("xi_law", C.XI_LAW)):
            if key in o.quantities.curve:
                v, s = o.quantities.curve[key]
                cols[col], cols[col + "_err"] = v, s
        curves["model"] = Frame(cols)
    profiles = None
    extra = {}
    if "profile" in m.tables:
        v, s = o.quantities.curve["v_model"]
        gp = grid["profile"]
        ids = np.asarray([m.profiles[i] for i in gp["profile"]], dtype=object)
        curves["profile_model"] = Frame({C.PROFILE_ID: ids, C.THETA_DEG: rad(gp["theta"]), C.H: gp["h"],
                                         C.Z: gp["z"], C.V_MODEL: v, C.V_MODEL_ERR: s})
        profiles, xi_table = _profile_tables(scene, p, o)
        curves["xi_by_angle"] = xi_table
    if m.has_beta:
        curves["master"] = _master_curve(o, curves.get("flow"), profiles)
    cutoff = _cutoff(scene, p, o) if m.cutoff and operation == "fit" else None
    if cutoff and cutoff["unreconciled"]:
        notes.append(f"{len(cutoff['unreconciled'])} run(s) the fitted law cannot reconcile with its cutoff "
                     "(see cutoff.unreconciled in result.json)")
    if cutoff and cutoff["active"]:
        notes.append(f"the cutoff constraint is active at {len(cutoff['active'])} run(s) (the best fit puts "
                     "h_stop or h_start on them; error bars are conditional on it): "
                     + ", ".join(str(a["run"]) for a in cutoff["active"][:6]))
    at = [k for k, r in o.reasons.items() if "at bound" in r]
    if at and operation == "fit":
        notes.append(f"parameter(s) {', '.join(at)} at a bound: the data prefer a value beyond it (no error bar); "
                     "the other error bars and the bands are conditional on it")
    parts = []
    if m.has_family:
        parts.append(f"flow rule ({m.flow_rule}) / h_stop ({m.family})" if m.has_beta else f"h_stop ({m.family})")
    if "h_start" in m.tables:
        parts.append(f"h_start ({m.h_start_law})")
    if "profile" in m.tables:
        parts.append(f"Bagnold profile{'s' if len(m.profiles) > 1 else ''} (xi {m.profile_xi})")
    slip = _profile_slip(p, o) if m.base_slip and "profile" in m.tables else None
    options = InclineSettings(
        units={k: v for k, v in scene.units.items() if k != "g_eff"}, xi_family=m.family, froude=m.convention,
        angle_factor=m.angle_factor, flow_rule=m.flow_rule, h_start_law=m.h_start_law, profile_xi=m.profile_xi,
        g_data_units=m.g, base_slip=m.base_slip, solid_fraction=m.solid_fraction,
        loss=scene.options.get("loss", "linear"),
        flow_velocity=_flow_velocity(scene.tables["flow"]) if "flow" in scene.tables else None,
        profile_slip_fraction=slip)
    if slip is not None:
        ft = scene.tables.get("flow")
        if ft is not None and ft.velocity == "surface" and abs((ft.slip or 0.0) - slip) > SLIP_NOTE:
            notes.append(f"the profiles' fitted basal slip is {slip:.3g} of their surface velocity (mean over "
                         f"{len(m.profiles)} profile(s)), the flow table's surface velocities were converted with "
                         f"slip = {ft.slip or 0.0:g}: where the flow runs slip like the profiles, leave out "
                         "[data.flow] slip (the profiles' fitted slip is then used) or give slip = "
                         f"{slip:.3g} (u_mean = (3/5 + 2/5 slip) u_surface)")
    stats = B.statistics(o) if operation == "fit" else None
    tables = B.table_info(scene, o)
    stopped = _stopped_runs(scene, p, o)
    if stopped:
        tables["flow"] = dataclasses.replace(tables["flow"], stopped_runs=tuple(stopped))
        bad = [s for s in stopped if not s["consistent"]]
        notes.append(f"{len(stopped)} stopped run(s) (u <= 0): {len(stopped) - len(bad)} at or below the fitted "
                     f"{'h_start' if 'h_start' in m.tables else 'h_stop'}(theta), as the cutoff requires"
                     + (f"; {len(bad)} above it" if bad else ""))
    return SceneResult(scene="incline", scene_file=None if scene.path is None else str(scene.path),
                       title=scene.title, operation=operation, model="incline: " + " + ".join(parts),
                       parameters=B.estimates(o, B.physical_length(scene.units)), derived=derived, observables={},
                       correlation=B.correlation(o) if operation == "fit" else None, statistics=stats,
                       options=options, tables=tables, notes=notes + B.gof_notes(stats), profiles=profiles,
                       curves=curves, cutoff=cutoff, extra=extra, outcome=o if operation == "fit" else None)


#: a note where the flow table's slip differs from the profiles' fitted one by more than this
SLIP_NOTE = 0.05


@dataclasses.dataclass(frozen=True)
class InclineSettings(Settings):
    """An incline result's settings (``result.options``): the xi family, the Froude number's
    convention (``froude``) and ``angle_factor``, the ``flow_rule``, the ``h_start_law``, how
    profiles' xi is tied (``profile_xi``), g in the data's units, whether the profiles have a
    ``base_slip``, the ``solid_fraction``, the ``loss``; where there is a flow table, which
    velocity its u column is (``flow_velocity``), and with slipping profiles their fitted slip
    fraction (``profile_slip_fraction``). An incline scene has one model: the fidelity fields
    of :class:`Settings` are None."""

    xi_family: str | None = None
    froude: str | None = None
    angle_factor: float | None = None
    flow_rule: str | None = None
    h_start_law: str | None = None
    profile_xi: str | None = None
    g_data_units: float | None = None
    base_slip: bool | None = None
    solid_fraction: float | None = None
    loss: str | None = None
    flow_velocity: str | None = None
    profile_slip_fraction: float | None = None

    _OPTIONAL = ("plot_x", "flow_velocity", "profile_slip_fraction")


def _profile_slip(p, o) -> float | None:
    """The mean over a scene's profiles of v_slip / v(h): each profile's fitted basal slip over
    its model's surface velocity (what ``[data.flow] slip`` means for a flow table), over the
    profiles whose model flows at the surface (None if none does)."""
    m = p.model
    theta, h, angle, prof = [], [], [], []
    a_index = {a: i for i, a in enumerate(m.angles)}
    for i, pid in enumerate(m.profiles):
        th_deg, hh, _ = p.data.profile_meta[pid]
        theta.append(math.radians(th_deg))
        h.append(hh)
        angle.append(a_index[angle_label(th_deg)])
        prof.append(i)
    x = {"theta": np.asarray(theta), "h": np.asarray(h), "z": np.asarray(h),
         "angle": np.asarray(angle, dtype=np.int32), "profile": np.asarray(prof, dtype=np.int32)}
    surface = np.asarray(m.profile_v(o.values, x), float)
    flowing = surface > 0  # (a profile whose model does not flow at its surface has no slip fraction)
    if not flowing.any():
        return None
    slips = np.array([o.values[f"v_slip[{pid}]"] for pid in m.profiles])[flowing] / surface[flowing]
    return float(np.mean(slips))


def _flow_velocity(table) -> str:
    """What the flow rule was fitted to, in words (result.json ``options.flow_velocity``)."""
    if table.velocity != "surface":
        return "mean (depth-averaged u)"
    if table.slip:
        whose = " (the profiles' fitted slip fraction)" if table.slip_fitted else ""
        return (f"surface: the flow rule is fitted to the depth average u_mean = {mean_over_surface(table):.4g} u "
                f"(Bagnold profile with a basal slip of {table.slip:.4g} u{whose}: 3/5 + 2/5 slip)")
    return "surface: the flow rule is fitted to the depth average u_mean = 3/5 u (Bagnold profile without slip)"


def _master_curve(o, flow, profiles):
    """The flow rule Fr = beta x (- Gamma) on x = h/h_stop over the data's range, with its
    1-sigma band from the covariance of (beta, Gamma)."""
    from ... import _columns as C
    from ..._result import Frame

    xs = [1.0]
    for fr in (flow, profiles):
        if fr is not None and C.H_OVER_H_STOP in fr:
            v = np.asarray(fr[C.H_OVER_H_STOP], float)
            v = v[np.isfinite(v)]
            if v.size:
                xs.append(float(v.max()))
    x = np.linspace(0.0, 1.08 * max(xs), 121)
    names = [k for k in ("beta", "Gamma") if k in o.values]
    y = o.values["beta"] * x - (o.values["Gamma"] if "Gamma" in o.values else 0.0)
    idx = [list(o.free).index(k) if k in o.free else None for k in names]
    cov = np.zeros((len(names), len(names)))
    for a, ia in enumerate(idx):
        for b, ib in enumerate(idx):
            if ia is not None and ib is not None:
                cov[a, b] = o.covariance[ia, ib]
    grad = np.stack([x, -np.ones_like(x)][:len(names)], axis=1)
    var = np.einsum("ij,jk,ik->i", grad, cov, grad)
    return Frame({C.X_GRID: x, C.FR_LINE: y, C.FR_LINE_ERR: np.sqrt(np.where(var >= 0, var, np.nan))})


def _stopped_runs(scene, p, o) -> list:
    if "flow" not in p.model.tables or not p.model.has_family:
        return []
    ft = scene.tables["flow"]
    stopped = np.flatnonzero(~(ft.columns["u"] > 0))
    if not len(stopped):
        return []
    th = np.radians(ft.columns["theta_deg"][stopped])
    hs = np.asarray(_h_stop_np(p.model, o.values, th))
    g = np.asarray(o.quantities.constraint["g"][0]) if "g" in o.quantities.constraint else None
    out = []
    for k, i in enumerate(stopped):
        f, r = ft.where(i)
        h = float(ft.columns["h"][i])
        ok = bool(g[i] <= 0) if g is not None else bool(h <= hs[k])
        out.append({"row": r, "file": f, "theta_deg": float(ft.columns["theta_deg"][i]), "h": h,
                    "h_stop_fitted": float(hs[k]), "h_over_h_stop": h / float(hs[k]) if hs[k] > 0 else None,
                    "consistent": ok})
    return out


def _h_stop_np(model, values, theta):
    from .... import incline

    return incline.h_stop(np.asarray(theta), family=model.family,
                          **{k: values[k] for k in family_names(model.family)})


def _profile_tables(scene, p, o):
    from ... import _columns as C
    from ..._result import Frame

    m = p.model
    pt = scene.tables["profile"]
    block = next(b for b in o.problem.blocks if b.table == "profile")
    sig = o.sigma["profile"]
    pred = o.quantities.pred["profile"][0]
    xi, xi_err = o.quantities.profile["xi"]
    rows = {k: [] for k in (C.PROFILE_ID, C.THETA_DEG, C.H, "n_points", C.XI, C.XI_ERR, "u_mean", "u_mean_err",
                            C.FR, C.FR_ERR_USED, "chi2")}
    extra = {C.V_SLIP: [], C.V_SLIP_ERR: [], "Fr_law": [], "Fr_law_err": [], C.H_OVER_H_STOP: []}
    for i, pid in enumerate(m.profiles):
        idx = pt.groups[pid]
        th_deg, h, n = p.data.profile_meta[pid]
        u, ue = _depth_average(block.x["z"][idx], block.y[idx], sig[idx], h)
        conv = float(froude_conversion(np.radians(th_deg), h, m.g, m.convention))
        for k, v in ((C.PROFILE_ID, str(pid)), (C.THETA_DEG, th_deg), (C.H, h), ("n_points", n),
                     (C.XI, float(xi[i])), (C.XI_ERR, float(xi_err[i])), ("u_mean", u), ("u_mean_err", ue),
                     (C.FR, u * conv), (C.FR_ERR_USED, ue * conv),
                     ("chi2", float(np.sum(((block.y[idx] - pred[idx]) / sig[idx]) ** 2)))):
            rows[k].append(v)
        if m.base_slip:
            extra[C.V_SLIP].append(o.values[f"v_slip[{pid}]"])
            extra[C.V_SLIP_ERR].append(o.stderr.get(f"v_slip[{pid}]", math.nan))
        if "fr_law" in o.quantities.profile:
            v, s = o.quantities.profile["fr_law"]
            extra["Fr_law"].append(float(v[i]))
            extra["Fr_law_err"].append(float(s[i]))
        if "h_over_h_stop" in o.quantities.profile:
            extra[C.H_OVER_H_STOP].append(float(o.quantities.profile["h_over_h_stop"][0][i]))
    cols = {k: np.asarray(v, dtype=object if k == C.PROFILE_ID else float) for k, v in rows.items()}
    cols.update({k: np.asarray(v, float) for k, v in extra.items() if v})
    from ..._build import per_run_columns

    cols.update(per_run_columns(m.profiles, [pt], cols))
    profiles = Frame(cols)
    # one row per angle
    xs = {k: [] for k in (C.THETA_DEG, C.TAN_THETA, C.XI, C.XI_ERR, C.N_PROFILES)}
    law = {C.XI_LAW: [], C.XI_LAW_ERR: []}
    for j, a in enumerate(m.angles):
        members = [i for i, pid in enumerate(m.profiles) if angle_label(p.data.profile_meta[pid][0]) == a]
        xs[C.THETA_DEG].append(float(a))
        xs[C.TAN_THETA].append(math.tan(math.radians(float(a))))
        if m.profile_xi == "per_angle":
            xs[C.XI].append(o.values[f"xi[{a}]"])
            xs[C.XI_ERR].append(o.stderr.get(f"xi[{a}]", math.nan))
        else:  # tied: the profiles' xi at their thickness (mean over the angle's profiles)
            xs[C.XI].append(float(np.mean(xi[members])))
            xs[C.XI_ERR].append(float(np.mean(xi_err[members])))
        xs[C.N_PROFILES].append(len(members))
        if "xi_law" in o.quantities.angle:
            v, s = o.quantities.angle["xi_law"]
            law[C.XI_LAW].append(float(v[j]))
            law[C.XI_LAW_ERR].append(float(s[j]))
    cols = {k: np.asarray(v, float) for k, v in xs.items()}
    cols.update({k: np.asarray(v, float) for k, v in law.items() if v})
    return profiles, Frame(cols)


def _cutoff(scene, p, o):
    """The cutoff constraints at the best fit: which are active, which cannot be reconciled,
    and (a flow table without h_stop data) the scale of h_stop that the runs allow."""
    c = p.data.constraints
    g = np.asarray(o.quantities.constraint["g"][0])[:len(c["h"])]
    active, unreconciled = [], []
    for i, (where, gi) in enumerate(zip(c["where"], g)):
        table, ref = where
        if table == "flow":
            f, r = scene.tables["flow"].where(ref)
            run = f"flow row {r}"
        else:
            run = f"profile {ref}"
        entry = {"run": run, "theta_deg": float(np.degrees(c["theta"][i])), "h": float(c["h"][i]),
                 "flowing": bool(c["flowing"][i]),
                 "needs": "h_stop(theta) < h" if c["flowing"][i] else
                 ("h <= h_start(theta)" if "h_start" in p.model.tables else "h <= h_stop(theta)"),
                 "log_ratio": float(gi)}
        if gi > 0:
            unreconciled.append(entry)
        elif gi > -10 * PENALTY_MARGIN:
            active.append(entry)
    from ..._result import Cutoff

    bracket = None
    m = p.model
    if "flow" in m.tables and "h_stop" not in m.tables:
        hs = np.asarray(_h_stop_np(m, o.values, c["theta"]))
        flowing = c["flowing"]
        hi = float(np.min(c["h"][flowing] / hs[flowing]))
        lo = float(np.max(c["h"][~flowing] / hs[~flowing])) if (~flowing).any() else 0.0
        lp = LENGTH_PARAM[m.family]
        bracket = {
            "parameter": lp, "factor_min": lo, "factor_max": hi,
            "min": lo * o.values[lp], "max": hi * o.values[lp],
            "meaning": (f"the flow table fixes beta/{lp}; multiplying {lp} and beta by a factor in "
                        f"[factor_min, factor_max) keeps every flowing run above h_stop and every stopped "
                        "run at or below it")}
    return Cutoff(constraints=int(len(g)), weight=PENALTY_WEIGHT, margin=PENALTY_MARGIN, active=tuple(active),
                  unreconciled=tuple(unreconciled), scale_bracket=bracket)


# --------------------------------------------------------------------------------------------
# `granjax compare`


@dataclasses.dataclass(frozen=True)
class LinearProfiles:
    """The baseline of a thin flow: ``v = v_slip + k z`` per profile (``k[profile]``)."""

    profiles: tuple
    base_slip: bool

    @property
    def names(self):
        return tuple(f"k[{p}]" for p in self.profiles) + (tuple(f"v_slip[{p}]" for p in self.profiles)
                                                            if self.base_slip else ())

    def _v(self, values, x):
        import jax.numpy as jnp

        k = jnp.stack([values[f"k[{p}]"] for p in self.profiles])[x["profile"]]
        v = k * x["z"]
        if self.base_slip:
            v = v + jnp.stack([values[f"v_slip[{p}]"] for p in self.profiles])[x["profile"]]
        return v

    def predict(self, values, x, constraints=None):
        import jax.numpy as jnp

        return {"profile": self._v(values, x["profile"])}, jnp.asarray(True), None

    def quantities(self, values, x, grid, constraints=None):
        import jax.numpy as jnp

        return {"pred/profile": self._v(values, x["profile"]), "exists": jnp.asarray(True)}


FORMULAS = {"rational": "h_stop = L (mu_2 - t)/(t - mu_1)", "exponential": "h_stop = A ln((mu_2 - mu_1)/(t - mu_1))",
            "power": "h_stop = xi_0 (t - mu_0)^-nu", "proportional": "Fr = beta h / h_stop",
            "offset": "Fr = beta h / h_stop - Gamma", "per_angle": "one free xi per angle",
            "tied": "xi from the flow rule: (2/5) F h / (Fr sqrt(c))",
            "linear": "v = v_slip + k z (per profile)", "bagnold": "v = v_slip + (2/3) F sqrt(g) (h^1.5 - (h-z)^1.5)/xi"}


def _variant(scene, **changes):
    """The scene with other settings (parameters of another family dropped, lengths fixed where
    a flow table needs it)."""
    raw = dict(scene.raw)
    raw.update({k: v for k, v in changes.items() if v is not None})
    params = dict(scene.parameters)
    fam = changes.get("xi_family")
    if fam is not None and fam != scene.setting("xi_family", "rational"):
        keep = set(family_names(fam)) | {"beta", "Gamma"}
        params = {k: v for k, v in params.items() if k in keep}
        if "flow" in scene.tables and "h_stop" not in scene.tables:
            params[LENGTH_PARAM[fam]] = {"value": 1.0, "vary": False}
    if changes.get("flow_rule") == "proportional":
        params.pop("Gamma", None)
    return dataclasses.replace(scene, raw=raw, parameters=params)


def _row(data, model, formula, o):
    from ..._kind import Candidate

    return Candidate(data=data, model=model, formula=formula, k=o.n_free, n=o.n_points, chi2=o.chi2,
                     aic=o.aic, bic=o.bic, status=o.status, converged=o.converged,
                     parameters=", ".join(f"{k}={o.values[k]:.4g}" for k in o.free[:8])
                     + (", ..." if len(o.free) > 8 else ""))


def compare(scene, p: InclinePlan, opts):
    from ..._driver import Problem, fit_one

    if _slip_from_profiles(scene, p):  # every candidate converts the flow table as the fit does
        scene, p, _ = _fit_flow_slip(scene, p, fit_one(_problem(scene, p), opts), opts)
    rows = []
    m = p.model
    global_tables = [t for t in m.tables if t != "profile"]
    if global_tables:
        sub = dataclasses.replace(scene, tables={k: t for k, t in scene.tables.items() if k != "profile"},
                                  parameters={k: v for k, v in scene.parameters.items()
                                              if not k.startswith(("xi[", "v_slip["))})
        data = "+".join(global_tables)
        for fam in FAMILIES:
            try:
                var = _variant(sub, xi_family=fam)
                q = plan(var)
            except DataError as exc:
                rows.append({"data": data, "model": fam, "formula": str(exc), "k": None, "n": None, "chi2": None,
                             "aic": None, "bic": None, "status": "bad_input", "converged": False, "parameters": ""})
                continue
            rows.append(_row(data, fam, FORMULAS[fam], fit_one(_problem(var, q), opts)))
        if "flow" in m.tables:
            for rule in ("proportional", "offset"):
                var = _variant(sub, flow_rule=rule)
                q = plan(var, flow_rule=rule)
                rows.append(_row(data + f" ({m.family})", f"flow rule {rule}", FORMULAS[rule],
                                 fit_one(_problem(var, q), opts)))
    if "profile" in m.tables:
        data = f"profile ({len(m.profiles)})"
        if m.has_family:
            data = "+".join(m.tables)
            for mode in ("per_angle", "tied"):
                var = _variant(scene, profile_xi=mode)
                q = plan(var, profile_xi=mode)
                rows.append(_row(data, f"profile xi {mode}", FORMULAS[mode], fit_one(_problem(var, q), opts)))
        else:
            rows.append(_row(data, "bagnold", FORMULAS["bagnold"], fit_one(_problem(scene, p), opts)))
            lin = LinearProfiles(m.profiles, m.base_slip)
            block = next(b for b in p.data.blocks if b.table == "profile")
            specs = {}
            for pid in m.profiles:
                th_deg, h, _ = p.data.profile_meta[pid]
                idx = block.x["profile"] == m.profiles.index(pid)
                vmax = float(np.max(np.abs(block.y[idx]))) or 1.0
                specs[f"k[{pid}]"] = ParamSpec(f"k[{pid}]", vmax / h, None, None, doc="linear shear rate")
            if m.base_slip:
                specs.update({k: s for k, s in p.specs.items() if k.startswith("v_slip[")})
            prob = Problem(scene.label, lin, (block,), specs, (specs,), {})
            rows.append(_row(data, "linear", FORMULAS["linear"], fit_one(prob, opts)))
    return rows


def check_length_fixed(specs, model: InclineModel, label) -> None:
    """A flow table without h_stop data fixes beta/L only: the length must then be fixed."""
    if "flow" in model.tables and "h_stop" not in model.tables and "h_start" not in model.tables:
        lp = LENGTH_PARAM[model.family]
        if specs[lp].vary:
            raise DataError(
                f"Invalid input in scene {safe(label, 200)}: key parameters.{lp}: a flow table without "
                f"an h_stop table constrains only beta/{lp}, not beta and {lp} separately; fix {lp} "
                f"(e.g. {lp} = {{ value = 1.0, vary = false }}) or add an h_stop table. The runs then "
                f"bound the scale of {lp} (result.json: cutoff.scale_bracket).")
