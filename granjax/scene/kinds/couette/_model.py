r"""Couette scenes: velocity and/or density profiles of a shear cell (docs/physics.md §1).

Which parameters exist is decided by the tables present:

=====================  ====================================================================
tables                 parameters
=====================  ====================================================================
velocity               log_v0, lam, lam_star
density                rho_cp, a, lam
velocity + density     log_v0, lam, lam_star, rho_cp, a  (``lam_link = "shared"``, the paper)
                       log_v0, lam_v, lam_star, rho_cp, a, lam_rho  (``lam_link = "separate"``)
=====================  ====================================================================

The model of the velocity table is :func:`granjax.couette.profile` at the scene's fidelity
(one_sided (velsol), symmetric (vcouette1), coupled), evaluated at the data's layers; the
density table is (delta) with (delphi): :math:`\rho_n = \rho_{cp}(1 - a\,\phi_n)`, with
:math:`\phi_n` of the same model (phisol, or the coupled closure's), or
:math:`\phi_n = e^{-n/\lambda_\rho}` with the separate link. Velocities are fitted in linear
space, ``(v - v_model)/sigma`` (deep creeping layers at zero or below are ordinary data).

Derived: ``v0 = exp(log_v0)``, ``s = exp(-1/lam_star)``, and for joint scenes the layer
coupling ``sigma = s/a``. Observables that do not depend on the fidelity (issue: a number to
publish must not depend on a hidden switch): the depths where the model velocity falls to
``v_0/2``, ``v_0/e`` and ``v_0/100`` (linear interpolation of ``ln v`` between layers) and the
free-volume decay length ``lam``; in the scene's length unit too where it has a bead diameter.
``lam`` is in layers of one grain: ``n = y/d`` enters through ``n/lam`` (phisol) and
``n(n+1)/(2 lam)`` (velsol), so for one physical profile ``lam d`` (the decay length of phi) is
what stays fixed, and the Gaussian width of the velocity, ``sqrt(lam) d``, makes ``lam`` scale
like ``1/d^2`` in the velocity's Gaussian regime.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..._result import Settings
from ..._spec import Block, ParamSpec, bucket, sigmas

FIDELITIES = ("one_sided", "symmetric", "coupled")
COST = {"one_sided": 0, "symmetric": 1, "coupled": 2}
LAYER_BOUNDS = (0.02, 200.0)
NO_SOLUTION = 1.0e3  # residual of every point where the model has no solution


def parameter_names(tables, lam_link="shared") -> list[str]:
    names = []
    if "velocity" in tables:
        names += ["log_v0", "lam_v" if lam_link == "separate" and "density" in tables else "lam",
                  "lam_star"]
    if "density" in tables:
        names += ["rho_cp", "a"]
        if "velocity" not in tables:
            names.append("lam")
        elif lam_link == "separate":
            names.append("lam_rho")
    return names


@dataclasses.dataclass(frozen=True)
class CouetteModel:
    """Static configuration of one Couette fit (hashable: it keys the compiled programs)."""

    fidelity: str
    n_grid: int
    wall: int | None
    integer: bool
    has_v: bool
    has_rho: bool
    lam_link: str = "shared"

    @property
    def names(self) -> tuple:
        tables = (("velocity",) if self.has_v else ()) + (("density",) if self.has_rho else ())
        return tuple(parameter_names(tables, self.lam_link))

    @property
    def tables(self) -> tuple:
        return (("velocity",) if self.has_v else ()) + (("density",) if self.has_rho else ())

    def _lam_v(self, values):
        return values["lam_v"] if "lam_v" in values else values["lam"]

    @property
    def closed_form(self) -> bool:
        """The one-sided model without a wall is a closed form at any (fractional) layer."""
        return self.fidelity == "one_sided" and self.wall is None

    def _grid_profile(self, values):
        """``(log_v, phi, exists)`` on the integer layers ``0 .. n_grid - 1`` (one solve)."""
        import jax.numpy as jnp

        from .... import couette

        grid = jnp.arange(self.n_grid)
        prof = couette.profile(grid, lam=self._lam_v(values), lam_star=values["lam_star"],
                               log_v0=values["log_v0"], fidelity=self.fidelity, n_layers=self.n_grid,
                               wall_at=self.wall)
        return prof.log_v, prof.phi, prof.exists

    def _sample(self, values, prof, n):
        """``(log_v, phi)`` of the velocity model at layer positions ``n``."""
        import jax.numpy as jnp

        if self.closed_form:
            lam, lam_star = self._lam_v(values), values["lam_star"]
            return values["log_v0"] - n / lam_star - n * (n + 1.0) / (2.0 * lam), jnp.exp(-n / lam)
        log_v, phi, _ = prof
        if self.integer:
            idx = jnp.clip(n.astype(jnp.int32), 0, self.n_grid - 1)
            return log_v[idx], phi[idx]
        grid = jnp.arange(self.n_grid, dtype=n.dtype)
        finite = jnp.where(jnp.isfinite(log_v), log_v, -1.0e4)
        return jnp.interp(n, grid, finite), jnp.interp(n, grid, phi)

    def _profile(self, values):
        import jax.numpy as jnp

        if self.closed_form or not self.has_v:
            return None, None, jnp.asarray(True)
        return self._grid_profile(values)

    def _rho(self, values, prof, n):
        from .... import couette
        import jax.numpy as jnp

        if not self.has_v:
            phi = jnp.exp(-n / values["lam"])
        elif self.lam_link == "separate":
            phi = jnp.exp(-n / values["lam_rho"])
        else:
            phi = self._sample(values, prof, n)[1]
        return couette.density(phi, rho_cp=values["rho_cp"], a=values["a"]), phi

    def predict(self, values, x, constraints=None):
        """Model values of each table at its rows ``x[table]["n"]``, whether the model has a
        solution (a scalar bool), and no constraint rows."""
        import jax.numpy as jnp

        prof = self._profile(values)
        out = {}
        if self.has_v:
            out["velocity"] = jnp.exp(self._sample(values, prof, x["velocity"]["n"])[0])
        if self.has_rho:
            out["density"] = self._rho(values, prof, x["density"]["n"])[0]
        return out, prof[2], None

    def quantities(self, values, x, grid):
        """Everything the result reports, from one solve of the model: the model at the data
        (``pred/<table>``), the curves on the grid (``curve/...``), the derived quantities
        (``derived/...``) and the observables (``obs/...``)."""
        import jax.numpy as jnp

        prof = self._profile(values)
        out = {}
        n = grid["n"]
        if self.has_v:
            # the data rows, the curve's grid and the integer layers sampled in one call (one
            # kernel, not three: XLA:CPU compiles each kernel on its own)
            at = (x["velocity"]["n"], n, grid["layers"])
            cuts = np.cumsum([a.shape[0] for a in at[:2]])
            log_all, phi_all = self._sample(values, prof, jnp.concatenate(at))
            log_pred, log_v, log_layers = jnp.split(log_all, cuts)
            out["pred/velocity"] = jnp.exp(log_pred)
            out["curve/v_model"] = jnp.exp(log_v)
            out["curve/phi_model"] = jnp.split(phi_all, cuts)[1]
            for name, drop in (("depth_half", math.log(2.0)), ("depth_e", 1.0),
                               ("depth_percent", math.log(100.0))):
                if self.closed_form:
                    out["obs/" + name] = _closed_form_depth(self._lam_v(values), values["lam_star"], drop)
                else:
                    out["obs/" + name] = _crossing(log_layers, values["log_v0"] - drop, grid["layers"])
            out["derived/v0"] = jnp.exp(values["log_v0"])
            out["derived/s"] = jnp.exp(-1.0 / values["lam_star"])
            if self.has_rho:
                out["derived/sigma"] = out["derived/s"] / values["a"]
        if self.has_rho:
            out["pred/density"] = self._rho(values, prof, x["density"]["n"])[0]
            rho, phi = self._rho(values, prof, n)
            out["curve/rho_model"] = rho
            out["curve/phi_model"] = phi
        for name in ("lam", "lam_v", "lam_rho"):
            if name in values:
                out["obs/" + name] = values[name] + 0.0
        out["exists"] = prof[2]
        return out


def _closed_form_depth(lam, lam_star, drop):
    r"""The exact depth where the one-sided model (velsol) ``ln v = ln v_0 - n/lam_* -
    n (n + 1) / (2 lam)`` has fallen by ``drop``: the positive root of
    :math:`n^2 / (2\lambda) + n (1/\lambda_* + 1/(2\lambda)) - \text{drop} = 0`, written as
    ``2 drop / (b + sqrt(b^2 + 2 drop / lam))`` (no cancellation, finite as lam -> inf)."""
    import jax.numpy as jnp

    b = 1.0 / lam_star + 0.5 / lam
    return 2.0 * drop / (b + jnp.sqrt(b * b + 2.0 * drop / lam))


def _crossing(log_v, target, layers):
    """First depth where ``log_v`` (on integer ``layers``) falls to ``target``, by linear
    interpolation of ``ln v`` between layers; NaN if it never does within the layers. For the
    grid fidelities (symmetric, coupled) this is the exact crossing of the model as the fit
    evaluates it: between layers the model is ``ln v`` interpolated linearly (``_sample``)."""
    import jax.numpy as jnp

    below = log_v <= target
    j = jnp.argmax(below)
    found = jnp.any(below) & (j > 0)
    j = jnp.maximum(j, 1)
    a, b = log_v[j - 1], log_v[j]
    frac = (a - target) / jnp.where(a > b, a - b, 1.0)
    return jnp.where(found, layers[j - 1] + frac, jnp.nan)


OBSERVABLE_DOCS = {
    "depth_half": "depth (layers) where the model velocity falls to v_0/2",
    "depth_e": "depth (layers) where the model velocity falls to v_0/e",
    "depth_percent": "depth (layers) where the model velocity falls to v_0/100",
    "lam": "free-volume decay length lambda, phi_n = exp(-n/lambda) (phisol)",
    "lam_v": "decay length lambda of the velocity profile's coupling (separate link)",
    "lam_rho": "decay length lambda of the density profile (separate link)",
}
DERIVED_DOCS = {
    "v0": ("wall-layer velocity v_0 = exp(log_v0)", "velocity"),
    "s": ("s = sigma a = exp(-1/lam_star)", ""),
    "sigma": ("layer coupling sigma = exp(-1/lam_star)/a", ""),
}


# --------------------------------------------------------------------------------------------
# the data of one profile: blocks, defaults, static configuration


@dataclasses.dataclass(frozen=True)
class CouetteData:
    """The blocks of one profile and its data-derived numbers (start hints, grid size)."""

    blocks: tuple
    n_max: float
    integer: bool
    v0_hint: float | None
    lam_hint: float
    lam_star_hint: float
    rho_max: float | None
    rho_min: float | None
    #: the deepest layer of the tables before their keep filters (sizes the model's grid)
    n_extent: float = 0.0


def profile_data(tables: dict, *, scale_errors: bool = False) -> CouetteData:
    """The blocks of one profile's tables (each already holding that profile's rows only);
    ``scale_errors``: the scene's option (:func:`~granjax.scene._spec.sigmas`)."""
    blocks = []
    hints = {}
    n_all = []
    rho_max = rho_min = None
    for name in ("velocity", "density"):
        t = tables.get(name)
        if t is None:
            continue
        rows = np.arange(t.n_rows)
        sig, rule = sigmas(t, rows, scale_errors=scale_errors)
        n = t.columns["n"][rows]
        y = t.columns["v" if name == "velocity" else "rho"][rows]
        blocks.append(Block(name, {"n": n}, y, sig, not rule.absolute_sigma, rule, rows,
                            pad_to=t.extent.profile_rows if t.extent else 0))
        n_all.append(n)
        if t.extent is not None and t.extent.n_max is not None:
            n_all.append(np.array([t.extent.n_max]))
        if name == "velocity":
            hints = _velocity_hints(n, y, sig)
        else:
            rho_max, rho_min = float(np.max(y)), float(np.min(y))
    n_data = np.concatenate([b.x["n"] for b in blocks])
    return CouetteData(tuple(blocks), float(np.max(n_data)), bool(np.all(n_data == np.round(n_data))),
                       hints.get("v0"), hints.get("lam", 2.0), hints.get("lam_star", 1.0), rho_max, rho_min,
                       n_extent=float(np.max(np.concatenate(n_all))))


def _velocity_hints(n, v, sig) -> dict:
    """Start values from the data: ln v(n) ~ quadratic (the one-sided model) through the points
    well above their noise."""
    order = np.argsort(n)
    v0 = float(v[order[0]])
    if not v0 > 0:
        v0 = float(np.max(np.abs(v)))
    ok = (v > 3 * sig) & (v > 0)
    lam, lam_star = 2.0, 1.0
    if ok.sum() >= 3:
        c2, c1, _ = np.polyfit(n[ok], np.log(v[ok]), 2)
        lam = -1.0 / (2.0 * c2) if c2 < -1e-3 else 50.0
        inv = -c1 - 1.0 / (2.0 * lam)
        lam_star = 1.0 / inv if inv > 1e-3 else 50.0
    return {"v0": v0, "lam": float(np.clip(lam, 0.05, 150.0)), "lam_star": float(np.clip(lam_star, 0.05, 150.0))}


def default_parameters(data: CouetteData, tables, lam_link="shared") -> dict:
    """The parameters the tables constrain, with start hints from ``data`` and the kind's
    fixed bounds."""
    lo, hi = LAYER_BOUNDS
    d = {}
    for name in parameter_names(tables, lam_link):
        if name == "log_v0":
            d[name] = ParamSpec(name, math.log(data.v0_hint), None, None,
                                doc="ln of the wall-layer velocity v_0")
        elif name in ("lam", "lam_v"):
            start = data.lam_hint if "velocity" in tables else 2.0
            d[name] = ParamSpec(name, start, lo, hi, unit="layers",
                                doc="free-volume decay length lambda" if name == "lam" else
                                "decay length lambda of the velocity profile")
        elif name == "lam_star":
            d[name] = ParamSpec(name, data.lam_star_hint, lo, hi, unit="layers",
                                doc="velocity coupling length lambda_*")
        elif name == "lam_rho":
            d[name] = ParamSpec(name, 2.0, lo, hi, unit="layers", doc="decay length lambda of the density profile")
        elif name == "rho_cp":
            d[name] = ParamSpec(name, data.rho_max, 0.0, None, doc="close-packed density (bulk)")
        elif name == "a":
            a0 = float(np.clip(1 - data.rho_min / data.rho_max, 0.01, 0.9)) if data.rho_max else 0.2
            d[name] = ParamSpec(name, a0, 0.0, 1.0, doc="free-volume fraction of the wall layer")
    return d


def starts(specs: dict) -> list[dict]:
    """The multistart grid: the given start plus 3 x 3 values of (lam, lam_star) (the joint chi2
    of velocity and density is multimodal where the two profiles pull lam apart)."""
    out = [specs]
    lam_name = "lam_v" if "lam_v" in specs else "lam"
    for lam in (0.7, 5.0, 100.0):
        for ls in (0.4, 3.0, 100.0):
            new = dict(specs)
            for k, v in ((lam_name, lam), ("lam_star", ls)):
                sp = specs.get(k)
                if sp is not None and sp.vary:
                    new[k] = sp.with_value(v)
            out.append(new)
    return out


def model_for(data_list, fidelity, options, tables, lam_link) -> CouetteModel:
    """One static configuration for every profile of a scene (grid bucketed)."""
    wall = options.get("wall_at")
    # sized for the tables before their keep filters: a filter does not change the program
    n_max = max(max(d.n_max, d.n_extent) for d in data_list)
    n_grid = int(wall) if wall is not None else bucket(int(math.ceil(n_max)) + 2, 32)
    return CouetteModel(fidelity=fidelity, n_grid=n_grid, wall=None if wall is None else int(wall),
                        integer=all(d.integer for d in data_list), has_v="velocity" in tables,
                        has_rho="density" in tables, lam_link=lam_link)


def grid_for(model: CouetteModel, n_max: float) -> dict:
    """Curve grid (static length) and the integer layers for the observables."""
    top = model.n_grid - 1 if model.wall is None else model.wall - 1
    if model.integer:
        n = np.arange(model.n_grid, dtype=float)
    else:
        n = np.linspace(0.0, float(top), 256)
    return {"n": np.minimum(n, float(top)), "layers": np.arange(model.n_grid, dtype=float)}


# --------------------------------------------------------------------------------------------
# the scene: checks (no JAX), fits at every requested fidelity, the chosen one's result

#: ``"auto"`` keeps a cheaper fidelity unless a costlier one lowers the AIC by at least this
#: (Burnham & Anderson: a model within 2 of the best has substantial support).
AIC_THRESHOLD = 2.0


@dataclasses.dataclass(frozen=True)
class CouettePlan:
    """Everything a Couette scene fit needs, checked without JAX."""

    ids: tuple  # profile ids (("all",) for one profile)
    datas: tuple  # CouetteData per profile
    specs: tuple  # {name: ParamSpec} per profile
    requested: str
    candidates: tuple
    lam_link: str
    tables: tuple
    multi: bool


def _profiles(scene):
    from ...._text import safe
    from ..._load import Problems, natural_key

    tables = scene.tables
    with_ids = {k: t for k, t in tables.items() if t.has_ids}
    if not with_ids:
        return ("all",), [dict(tables)]
    ids = sorted(set().union(*(set(t.ids) for t in with_ids.values())), key=natural_key)
    probs = Problems(f"scene {scene.label}")
    for name, t in with_ids.items():
        present = set(t.ids)
        missing = [p for p in ids if p not in present]
        if missing:
            probs.add(f"table {name!r} has no rows for profile_id {', '.join(safe(m) for m in missing[:5])} "
                      "that another table has", file=t.files[0] if t.files else None)
    probs.raise_if_any()
    return tuple(ids), [{k: (t.profile(p) if t.has_ids else t) for k, t in tables.items()} for p in ids]


def plan(scene, fidelity=None) -> CouettePlan:
    from ...._errors import DataError
    from ..._spec import merge_parameters

    tables = tuple(t for t in ("velocity", "density") if t in scene.tables)
    lam_link = scene.setting("lam_link", "shared")
    if lam_link == "separate" and tables != ("velocity", "density"):
        raise DataError(f"Invalid input in scene {scene.label}: key lam_link: 'separate' gives the "
                        "velocity and the density profiles their own lambda; it needs both tables.")
    ids, per = _profiles(scene)
    scale_errors = bool(scene.options.get("scale_errors", False))
    datas = tuple(profile_data(t, scale_errors=scale_errors) for t in per)
    have = " and ".join(tables)
    specs = tuple(merge_parameters(default_parameters(d, tables, lam_link), scene.parameters, scene.label,
                                   context=f"with {have} data" + (f" and lam_link = {lam_link!r}"
                                                                   if len(tables) == 2 else ""),
                                   n_points=sum(b.n for b in d.blocks))
                  for d in datas)
    requested = fidelity or scene.setting("fidelity", "auto")
    if "velocity" not in tables:
        candidates = ("one_sided",)
    elif requested == "auto":
        candidates = FIDELITIES
    else:
        candidates = (requested,)
    wall = scene.options.get("wall_at")
    if wall is not None:
        deepest = max(d.n_max for d in datas)
        if deepest >= wall:
            raise DataError(f"Invalid input in scene {scene.label}: options.wall_at = {wall} but the data "
                            f"reach layer {deepest:g}; the stationary wall must be below every data layer.")
    return CouettePlan(ids, datas, specs, requested, candidates, lam_link, tables, len(ids) > 1 or ids != ("all",))


def _problems(scene, p: CouettePlan, fidelity, label_of=None):
    from ..._driver import Problem

    model = model_for(p.datas, fidelity, scene.options, p.tables, p.lam_link)
    n_layers = scene.options.get("n_layers")
    if n_layers is not None and model.wall is None and n_layers > model.n_grid:
        model = dataclasses.replace(model, n_grid=bucket(int(n_layers), 32))
    grid = grid_for(model, max(d.n_max for d in p.datas))
    out = []
    for pid, d, specs in zip(p.ids, p.datas, p.specs):
        out.append(Problem(label=scene.label, model=model, blocks=d.blocks, specs=specs,
                           starts=tuple(starts(specs)), grid=grid, pid=pid))
    return out


def _warm_starts(specs, outcomes):
    """A costlier fidelity starts from the cheaper ones' optima, then from the grid."""
    out = [dict((k, s.with_value(o.values[k])) for k, s in specs.items()) for o in outcomes
           if o is not None and all(np.isfinite(o.values[k]) for k in specs)]
    return out + starts(specs)


def choose(outcomes: dict) -> tuple:
    """``(fidelity, reason)`` by AIC among the fits that converged with a model solution."""
    ok = {f: o for f, o in outcomes.items() if o.converged and o.exists}
    table = ", ".join(f"{f} {o.aic:.4g}" + ("" if f in ok else f" ({o.status.replace('_', ' ')})")
                      for f, o in outcomes.items())
    if not ok:
        f = min(outcomes, key=lambda k: COST[k])
        return f, f"no fidelity converged with a model solution (AIC: {table}); reporting {f}"
    best = min(ok, key=lambda f: ok[f].aic)
    for f in sorted(ok, key=lambda k: COST[k]):
        if ok[f].aic - ok[best].aic < AIC_THRESHOLD:
            if len(outcomes) == 1:
                return f, "given in the scene"
            if f == best:
                return f, f"lowest AIC ({table})"
            return f, (f"AIC {table}: {best} is lower by {ok[f].aic - ok[best].aic:.3g} < "
                       f"{AIC_THRESHOLD:g}, so the cheaper {f} is kept")
    return best, f"lowest AIC ({table})"  # pragma: no cover - the loop always returns


def _length(scene):
    """``(bead diameter, unit)`` where the scene has a physical length unit, else None."""
    from ..._build import length_of

    return length_of(scene.units)


def fit(scene, p: CouettePlan, opts, progress=None):
    """Fit every candidate fidelity (each at its own optimum), choose per profile by AIC."""
    from ... import _driver as D

    fits: dict = {}
    problems = {fid: _problems(scene, p, fid) for fid in p.candidates}
    if not p.multi:  # (a batch's fit_many prefetches its own program)
        for fid in p.candidates:  # each fidelity's program loads while the one before it fits
            D.prefetch(problems[fid][:1], opts)
    scout = _scout(scene, p, opts, progress)
    for fid in p.candidates:
        probs = problems[fid]
        previous = [fits[f] for f in fits] or scout
        if not p.multi:
            st = None if not previous else _warm_starts(probs[0].specs, [o[0] for o in previous])
            fits[fid] = [D.fit_one(probs[0], opts, starts=st)]
            continue
        fits[fid] = _fit_batch(probs, previous, p, fid, opts, progress)
    choices = [choose({f: fits[f][i] for f in fits}) for i in range(len(p.ids))]
    return fits, choices


def _scout(scene, p: CouettePlan, opts, progress) -> list:
    """A batch asking for ``coupled`` alone (velocity or density, not both) starts each profile
    from its symmetric optimum, as ``auto``'s coupled stage does, not from the data's hint: the
    symmetric batch is cheap (a closed recursion, no inner Newton solve), and the coupled fit
    from it converges in fewer steps and almost never needs the multistart grid, whose hopeless
    starts run a vmapped chunk to its step budget (benchmarks/DESIGN.md, "Coupled batches").
    Returns ``[symmetric outcomes]``, or ``[]`` where no scout
    is run (a single profile fits its whole grid anyway; a joint table gets the grid at once)."""
    if not p.multi or p.candidates != ("coupled",) or len(p.tables) == 2:
        return []
    return [_fit_batch(_problems(scene, p, "symmetric"), [], p, "symmetric, to start coupled from",
                       opts, progress)]


def _fit_batch(probs, previous, p, fid, opts, progress):
    """Every profile from one start first (its data's hint, or the richest cheaper fidelity's
    optimum: in ``auto``, coupled starts from symmetric as a batch asking for coupled alone
    does, and one_sided's optimum as a second start changed none of the 200 fits below),
    then, for a profile that failed there, the cheaper fit's optimum with a smaller lam_star
    (:func:`_continuation`), then the whole multistart grid only for the profiles that failed
    both. A joint velocity + density table, whose chi2 is multimodal, gets the whole grid at
    once.

    With the cheaper fidelities' fits at hand, the profiles run in the order of their cost
    there (those that ended at a bound, or took the most steps, last): a vmapped chunk runs
    until its slowest member ends, and the slow ones then share chunks (members of a vmapped
    call do not interact, so the fits are the same; benchmarks/DESIGN.md, "Coupled batches")."""
    from ... import _driver as D

    joint = len(p.tables) == 2
    if previous:  # the richest cheaper fit's optimum (a joint table: every cheaper optimum)
        def first(i):
            return _warm_starts(probs[i].specs, [o[i] for o in reversed(previous)])[:len(previous) if joint else 1]
    elif joint:
        def first(i):
            return probs[i].starts
    else:
        def first(i):
            return probs[i].starts[:1]
    order = list(range(len(probs)))
    if previous:
        order.sort(key=lambda i: _cost_hint(previous[-1][i]))
    firsts = [first(i) for i in order]  # built once (the progress count built them a second time)
    bar = progress(f"{len(probs)} profiles ({fid})", sum(map(len, firsts))) if progress else None
    ran = D.fit_many([probs[i] for i in order], opts, starts_of=firsts.__getitem__, progress=bar)
    outs = [None] * len(probs)
    for i, o in zip(order, ran):
        outs[i] = o
    if bar is not None:
        bar(None)
    if joint:
        return outs
    if previous:
        _continuation(probs, previous, outs, opts, progress, fid)
    again = [i for i, o in enumerate(outs) if not _ok(o)]
    if again:
        sub = [probs[i] for i in again]
        bar = progress(f"{len(sub)} profiles again, from {len(sub[0].starts)} starts ({fid})",
                       len(sub) * len(sub[0].starts)) if progress else None
        retry = D.fit_many(sub, opts, progress=bar)
        if bar is not None:
            bar(None)
        for i, o in zip(again, retry):
            if _ok(o) or not _ok(outs[i]):
                outs[i] = o if _ok(o) or o.chi2 < outs[i].chi2 else outs[i]
    return outs


def _ok(o) -> bool:
    return o.converged and o.exists


def _cost_hint(o) -> tuple:
    """Sort key of a profile by its cheaper fit: those that ended at a bound or failed last,
    then by steps taken."""
    return (o.status == "at_bound" or not _ok(o), o.n_steps)


#: lam_star factors tried, one after the other, from the cheaper fit's optimum (see _continuation).
CONTINUATION = (0.7, 0.5, 0.35, 0.25)


def _continuation(probs, previous, outs, opts, progress, fid) -> None:
    """Refit, in place, the profiles whose fit failed from the cheaper fidelity's optimum, from
    that optimum with lam_star times each factor of :data:`CONTINUATION` in turn (only the
    profiles still failing go on to the next factor).

    Why: the richer closure has no localized solution at part of the cheaper one's optima (the
    coupled free-volume closure needs a more strongly decaying coupling than the symmetric
    bracket, physics.md §1.3), and a fit cannot start where the model has no solution. A
    smaller lam_star (a coupling s = exp(-1/lam_star) further below 1) brings the start back
    where one exists. On the campaign of :func:`_fit_batch`, 23 of 200 coupled fits had no
    solution at the symmetric optimum; all 23 converged from these starts, where the
    multistart grid, whose hopeless starts run vmapped chunks to their step budget, had not
    finished after 5 minutes."""
    from ... import _driver as D

    base = [next((o[i] for o in reversed(previous) if all(np.isfinite(o[i].values[k]) for k in probs[i].specs)),
                 None) for i in range(len(probs))]
    for factor in CONTINUATION:
        todo = [i for i, o in enumerate(outs) if not _ok(o) and base[i] is not None
                and probs[i].specs.get("lam_star") is not None and probs[i].specs["lam_star"].vary]
        if not todo:
            return
        def start(j, factor=factor):
            i = todo[j]
            sp = probs[i].specs
            return [{k: s.with_value(base[i].values[k] * (factor if k == "lam_star" else 1.0)) for k, s in sp.items()}]
        bar = progress(f"{len(todo)} profiles again, lam_star x {factor:g} ({fid})", len(todo)) if progress else None
        for i, o in zip(todo, D.fit_many([probs[i] for i in todo], opts, starts_of=start, progress=bar)):
            if _ok(o):
                outs[i] = o
        if bar is not None:
            bar(None)


def _observables(scene, o):
    from ..._build import quantity

    length = _length(scene)
    return {name: quantity(o, pair, name, unit="layers", doc=OBSERVABLE_DOCS[name], length=length)
            for name, pair in o.quantities.obs.items()}


def _derived(scene, o):
    from ..._build import quantity

    out = {}
    for name, pair in o.quantities.derived.items():
        doc, unit = DERIVED_DOCS[name]
        out[name] = quantity(o, pair, name, unit=scene.units.get("velocity", "") if unit == "velocity" else "",
                             doc=doc)
    return out


def _curves(o, pid=None, length=None) -> dict:
    """velocity.csv, density.csv (data with model, band and residual) and model.csv (grid; with
    ``length = (bead diameter, unit)`` its distance from the moving wall ``y`` in that unit too)."""
    from ... import _columns as C
    from ..._result import Frame

    out = {}
    tag = {} if pid is None else {C.PROFILE_ID: None}
    for b in o.problem.blocks:
        v, s = o.quantities.pred[b.table]
        name = (C.V, C.V_ERR_USED, C.V_MODEL, C.V_MODEL_ERR) if b.table == "velocity" else \
            (C.RHO, C.RHO_ERR_USED, C.RHO_MODEL, C.RHO_MODEL_ERR)
        cols = {C.N: b.x["n"], name[0]: b.y, name[1]: o.sigma[b.table], name[2]: v, name[3]: s,
                C.RESIDUAL: (b.y - v) / o.sigma[b.table]}
        if tag:
            cols = {C.PROFILE_ID: np.full(b.n, str(pid), dtype=object), **cols}
        out[b.table] = Frame(cols)
    grid = o.problem.grid["n"]
    n_max = max(float(np.max(b.x["n"])) for b in o.problem.blocks)
    keep = grid <= n_max + 1.0
    cols = {C.N: grid[keep]}
    if length is not None:
        cols[C.Y] = grid[keep] * length[0]
    for key, col in (("v_model", C.V_MODEL), ("phi_model", C.PHI_MODEL), ("rho_model", C.RHO_MODEL)):
        if key in o.quantities.curve:
            v, s = o.quantities.curve[key]
            cols[col] = v[keep]
            if col != C.PHI_MODEL:
                cols[col + "_err"] = s[keep]
    if tag:
        cols = {C.PROFILE_ID: np.full(int(keep.sum()), str(pid), dtype=object), **cols}
    out["model"] = Frame(cols)
    return out


def _user_curves(scene, curves: dict) -> dict:
    """velocity.csv and density.csv with the user's own columns of each row beside granjax's
    (their position column in their unit, run ids, per-run columns; checked row by row on n)."""
    from ..._build import with_user_columns

    return {k: with_user_columns(f, scene.tables[k], check="n") if k in ("velocity", "density") else f
            for k, f in curves.items()}


def _fidelity_rows(fits, i):
    from ..._result import FidelityFit

    rows = []
    for f, outs in fits.items():
        o = outs[i]
        rows.append(FidelityFit(
            fidelity=f, status=o.status, chi2=o.chi2, aic=o.aic, bic=o.bic, n_steps=o.n_steps,
            parameters={k: {"value": o.values[k], "stderr": o.stderr.get(k)} for k in o.values},
            observables={k: {"value": _finite(v), "stderr": _finite(e)} for k, (v, e) in o.quantities.obs.items()}))
    return rows


def _finite(x):
    x = float(np.asarray(x))
    return x if math.isfinite(x) else None


def observable_spread(rows, chosen) -> dict:
    """How far the observables move between the fidelities ``auto`` compared (the converged
    ones): per observable the range of the values and that range in error bars of the chosen
    fidelity's value. ``lam_star`` is not among them (it means something else at each
    fidelity); the depths and ``lam`` are meant to agree where two fidelities fit the data."""
    ok = [r for r in rows if r["status"] in ("converged", "at_bound")]
    base = next((r for r in rows if r["fidelity"] == chosen), None)
    if len(ok) < 2 or base is None:
        return {}
    out = {}
    for name, ref in base["observables"].items():
        vals = [r["observables"][name]["value"] for r in ok if r["observables"].get(name, {}).get("value") is not None]
        if len(vals) < 2:
            continue
        span = max(vals) - min(vals)
        err = ref["stderr"]
        out[name] = {"range": span, "in_stderr": span / err if err else None,
                     "fidelities": [r["fidelity"] for r in ok]}
    return out


def _notes(o):
    at = [k for k, r in o.reasons.items() if "at bound" in r]
    if at:
        return [f"parameter(s) {', '.join(at)} at a bound: the data prefer a value beyond it (no error "
                "bar); the error bars of the other parameters, of the derived quantities, the observables "
                "and the curves' bands are conditional on it"]
    return []


def _model_text(p, fid):
    names = {"one_sided": "one-sided layer model (velsol)", "symmetric": "symmetric recursion (vcouette1)",
             "coupled": "coupled free-volume closure"}
    link = f", lam {p.lam_link}" if len(p.tables) == 2 else ""
    return "Couette " + " + ".join(p.tables) + f": {names[fid]}{link}"


@dataclasses.dataclass(frozen=True)
class CouetteSettings(Settings):
    """A Couette result's settings (``result.options``): beside :class:`Settings`' units and
    fidelity, the ``lam_link`` of velocity and density, the ``loss``, how ``residuals`` are
    formed, the AIC margin of the fidelity choice (``aic_threshold``), the layers the
    recursion computed and the moving wall's position (``wall_at``, in the table's positions);
    the fidelities' ``observable_spread`` (one profile, several fidelities fitted), or a batch's
    ``fidelity_counts`` and ``n_profiles``."""

    lam_link: str | None = None
    loss: str | None = None
    residuals: str | None = None
    aic_threshold: float | None = None
    layers_computed: int | None = None
    wall_at: float | None = None
    observable_spread: dict | None = None
    fidelity_counts: dict | None = None
    n_profiles: int | None = None

    _OPTIONAL = ("plot_x", "observable_spread", "fidelity_counts", "n_profiles")


def _settings(scene, p: CouettePlan, model, loss: str, **fidelity) -> CouetteSettings:
    return CouetteSettings(units={k: v for k, v in scene.units.items() if k != "g_eff"}, lam_link=p.lam_link,
                           loss=loss, residuals="linear space: (value - model) / sigma", aic_threshold=AIC_THRESHOLD,
                           layers_computed=model.n_grid, wall_at=model.wall, **fidelity)


def result(scene, p: CouettePlan, fits, choices, opts):
    from ... import _build as B
    from ..._result import FidelityCount, Frame, SceneResult

    notes = list(scene.notes)
    model = fits[p.candidates[0]][0].problem.model

    def settings(**fidelity):
        return _settings(scene, p, model, opts.loss, fidelity_requested=p.requested, **fidelity)
    if not p.multi:
        fid, reason = choices[0]
        o = fits[fid][0]
        curves, tests = _user_curves(scene, _curves(o, length=_length(scene))), {}
        if p.tables == ("velocity", "density") and p.lam_link == "shared" and o.converged:
            from ..._shared_lambda import bootstrap_draws, shared_lambda_test

            tests["shared_lambda"], curves["shared_lambda_profile"] = shared_lambda_test(
                scene, p, fits, fid, opts, n_bootstrap=bootstrap_draws(scene))
        stats = B.statistics(o)
        rows = _fidelity_rows(fits, 0) if len(fits) > 1 else None
        return SceneResult(
            scene="couette", scene_file=None if scene.path is None else str(scene.path), title=scene.title,
            operation="fit", model=_model_text(p, fid), parameters=B.estimates(o, _length(scene)), derived=_derived(scene, o),
            observables=_observables(scene, o), correlation=B.correlation(o), statistics=stats,
            options=settings(fidelity=fid, fidelity_reason=reason,
                             observable_spread=observable_spread(rows, fid) if rows else None),
            tables=B.table_info(scene, o), notes=notes + _notes(o) + B.gof_notes(stats), curves=curves,
            fidelities=rows, tests=tests, outcome=o)
    outs = [fits[f][i] for i, (f, _) in enumerate(choices)]
    chosen = np.asarray([f for f, _ in choices], dtype=object)
    prof = B.profile_rows(p.ids, outs, {"fidelity": chosen}, length=_length(scene),
                          units=dict.fromkeys(OBSERVABLE_DOCS, "layers"))
    curves: dict = {}
    for pid, o in zip(p.ids, outs):
        for name, frame in _curves(o, pid, _length(scene)).items():
            curves.setdefault(name, []).append(frame)
    curves = {k: Frame({c: np.concatenate([f[c] for f in v]) for c in v[0].names}) for k, v in curves.items()}
    curves = _user_curves(scene, curves)
    prof = Frame({**prof.columns, **B.per_run_columns(p.ids, [scene.tables[t] for t in p.tables], prof.columns)})
    counts = {f: int(np.sum(chosen == f)) for f in fits}
    stats = B.batch_statistics(outs)
    n_bad = sum(not o.converged for o in outs)
    if n_bad:
        notes.append(f"{n_bad} of {len(outs)} profile fit(s) did not converge or have no model solution "
                     "(see the status column of profiles.csv)")
    fid_main = max(counts, key=counts.get)
    return SceneResult(
        scene="couette", scene_file=None if scene.path is None else str(scene.path), title=scene.title,
        operation="fit", model=_model_text(p, fid_main) + f", {len(p.ids)} profiles", parameters={},
        derived={}, observables={}, correlation=None, statistics=stats,
        options=settings(fidelity=fid_main if len(set(chosen)) == 1 else "per profile",
                         fidelity_reason=choices[0][1] if len(set(chosen)) == 1 and len(fits) == 1 else
                         "chosen per profile by AIC (see profiles.csv, column fidelity)",
                         fidelity_counts=counts, n_profiles=len(p.ids)),
        tables=B.table_info(scene, outs), notes=notes + B.gof_notes(stats), profiles=prof, curves=curves,
        fidelities=[FidelityCount(fidelity=f, profiles_chosen=counts[f], aic_total=float(sum(o.aic for o in fits[f])),
                                  n_converged=int(sum(o.converged for o in fits[f]))) for f in fits]
        if len(fits) > 1 else None)


def simulate(scene, p: CouettePlan, fidelity=None):
    from ... import _build as B
    from ..._driver import evaluate
    from ..._result import SceneResult

    fid = fidelity or (p.requested if p.requested != "auto" else "one_sided")
    fid = fid if "velocity" in p.tables else "one_sided"
    probs = _problems(scene, p, fid)
    o = evaluate(probs[0], {k: s.value for k, s in probs[0].specs.items()})
    notes = [] if o.exists else [f"the {fid} model has no solution at these parameter values"]
    return SceneResult(
        scene="couette", scene_file=None if scene.path is None else str(scene.path), title=scene.title,
        operation="simulate", model=_model_text(p, fid), parameters=B.estimates(o, _length(scene)), derived=_derived(scene, o),
        observables=_observables(scene, o), correlation=None, statistics=None,
        options=_settings(scene, p, o.problem.model, scene.options.get("loss", "linear"), fidelity_requested=fid,
                          fidelity=fid, fidelity_reason="simulate"),
        tables=B.table_info(scene, o), notes=notes, curves=_curves(o, length=_length(scene)))


# --------------------------------------------------------------------------------------------
# `granjax compare`: every fidelity against the baselines a lab fits, on the velocity table


@dataclasses.dataclass(frozen=True)
class BaselineModel:
    """A pure exponential ``v0 exp(-n/ell)`` or a Gaussian ``v0 exp(-n^2/(2 w^2))`` centred on
    the wall: the profiles every lab fits first."""

    shape: str  # "exponential" | "gaussian"

    @property
    def names(self):
        return ("log_v0", "ell" if self.shape == "exponential" else "w")

    def _v(self, values, n):
        import jax.numpy as jnp

        if self.shape == "exponential":
            return jnp.exp(values["log_v0"] - n / values["ell"])
        return jnp.exp(values["log_v0"] - n * n / (2.0 * values["w"] ** 2))

    def predict(self, values, x, constraints=None):
        import jax.numpy as jnp

        return {"velocity": self._v(values, x["velocity"]["n"])}, jnp.asarray(True), None

    def quantities(self, values, x, grid):
        import jax.numpy as jnp

        return {"pred/velocity": self._v(values, x["velocity"]["n"]), "exists": jnp.asarray(True)}


FORMULAS = {"one_sided": "ln v = ln v0 - n/lam_star - n(n+1)/(2 lam) (velsol)",
            "symmetric": "v_n = c_n (v_{n-1} + v_{n+1}), c_n = exp(-1/lam_star - n/lam) (vcouette1)",
            "coupled": "vcouette1 with the full flux closure for phi_n",
            "exponential": "v = v0 exp(-n/ell)", "gaussian": "v = v0 exp(-n^2/(2 w^2))"}


def compare(scene, p: CouettePlan, opts):
    from ... import _driver as D

    if "velocity" not in p.tables:
        from ...._errors import DataError

        raise DataError(f"Invalid input in scene {scene.label}: `compare` ranks velocity-profile models "
                        "(fidelities, exponential, Gaussian) and needs a velocity table.")
    vel = dataclasses.replace(p, tables=("velocity",), lam_link="shared",
                              datas=tuple(dataclasses.replace(d, blocks=tuple(b for b in d.blocks
                                                                              if b.table == "velocity"))
                                          for d in p.datas),
                              specs=tuple({k: s for k, s in sp.items() if k in ("log_v0", "lam", "lam_v", "lam_star")}
                                          for sp in p.specs))
    vel = dataclasses.replace(vel, specs=tuple({("lam" if k == "lam_v" else k): dataclasses.replace(s, name="lam")
                                                if k == "lam_v" else s for k, s in sp.items()} for sp in vel.specs))
    rows = []
    if p.tables == ("velocity", "density") and not p.multi:
        from ..._shared_lambda import bootstrap_draws, shared_lambda_test

        shared_plan = dataclasses.replace(p, lam_link="shared")
        fits, choices = fit(scene, shared_plan, opts)
        fid = choices[0][0]
        test, _ = shared_lambda_test(scene, shared_plan, fits, fid, opts, n_bootstrap=bootstrap_draws(scene))
        o = fits[fid][0]
        note = (f"2 ln(L_sep/L_shared) = {test['statistic']:.4g}, p = {test['p_value']:.3g} ({test['method']}"
                + (f", {test['n_bootstrap']} draws" if test["n_bootstrap"] else "") + ")")
        from ..._kind import Candidate

        rows.append(dataclasses.replace(_compare_row("velocity+density", f"lam shared ({fid})",
                                                     "one lam for both profiles", [o]), parameters=note))
        sep = test["separate"]
        rows.append(Candidate(data="velocity+density", model=f"lam separate ({fid})", formula="lam_v and lam_rho",
                              k=o.n_free + 1, n=o.n_points, chi2=sep["chi2"], aic=sep["aic"],
                              bic=sep["aic"] - 2 * (o.n_free + 1) + math.log(o.n_points) * (o.n_free + 1),
                              status=sep["status"], converged=sep["status"] in ("converged", "at_bound"),
                              parameters=f"lam_v={test['lam_v']['value']:.4g}, "
                              f"lam_rho={test['lam_rho']['value']:.4g}"))
    label = "velocity" + (f" ({len(p.ids)} profiles)" if p.multi else "")
    for fid in FIDELITIES:
        outs = [D.fit_one(pr, opts) for pr in _problems(scene, vel, fid)]
        rows.append(_compare_row(label, f"granjax {fid}", FORMULAS[fid], outs))
    for shape in ("exponential", "gaussian"):
        outs = []
        for d, specs in zip(vel.datas, vel.specs):
            lv = specs["log_v0"]
            sp = {"log_v0": lv, ("ell" if shape == "exponential" else "w"):
                  ParamSpec("ell" if shape == "exponential" else "w", 2.0, 0.01, 1e3, unit="layers")}
            st = [sp] + [dict(sp, **{k: sp[k].with_value(v)}) for k in list(sp)[1:] for v in (0.5, 10.0)]
            model = BaselineModel(shape)
            outs.append(D.fit_one(D.Problem(scene.label, model, d.blocks, sp, tuple(st), {}), opts))
        rows.append(_compare_row(label, shape, FORMULAS[shape], outs))
    return rows


def _compare_row(data, model, formula, outs):
    status = max((o.status for o in outs), key=lambda s: ("converged", "at_bound", "not_converged",
                                                            "no_solution").index(s))
    params = "; ".join(", ".join(f"{k}={o.values[k]:.4g}" for k in o.free) for o in outs[:3])
    from ..._kind import Candidate

    return Candidate(data=data, model=model, formula=formula, k=sum(o.n_free for o in outs),
                     n=sum(o.n_points for o in outs), chi2=float(sum(o.chi2 for o in outs)),
                     aic=float(sum(o.aic for o in outs)), bic=float(sum(o.bic for o in outs)),
                     status=status, converged=all(o.converged for o in outs),
                     parameters=params + ("; ..." if len(outs) > 3 else ""))
