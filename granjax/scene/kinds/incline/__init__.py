"""The incline scene kind: flows down a rough inclined plane, the flow rule, h_stop and h_start
curves and velocity profiles (docs/physics.md §2). Model, plan and result:
:mod:`granjax.scene.kinds.incline._model`."""

from __future__ import annotations

import numpy as np

from ...._text import safe
from ..._kind import SceneKind, TableSpec

#: steady dense flows down a rough incline: angles between these (degrees) are plausible; the
#: Pouliquen flow rule and h_stop law are measured between about 18 and 35 degrees (glass beads,
#: sand), steady flow needs tan(theta) between mu_1 and mu_2, and beyond ~60 degrees no granular
#: material flows steadily (it accelerates)
ANGLE_PLAUSIBLE = (5.0, 60.0)
#: every angle below this (in a theta_deg column) reads as radians (pi/2 = 1.571): exit 2
ANGLE_RADIANS = 1.6
#: thickness in grain diameters: a flowing layer h below the first is thinner than half a grain
#: (surely a unit mistake, exit 2; h_stop and h_start are not checked there, as h_stop -> 0 where
#: tan(theta) -> mu_2); any thickness above the second gets a note (dense flows run 2-100 d)
THICKNESS_GRAINS = (0.5, 1000.0)
#: flowing thicknesses h (flow and profile tables) against the h_stop table: h_stop falls with
#: the angle, so an h_stop measured at an angle as steep as a run's or steeper is at most the
#: run's own h_stop, and a layer thinner than its h_stop does not flow. Every run more than the
#: first factor thinner than that h_stop is refused (exit 2: the tables' thicknesses are in
#: different units); runs thinner than it get a note, and so does a table whose every run is
#: more than the second factor thicker (dense flows run 1-30 h_stop)
THICKNESS_VS_STOP = (10.0, 1000.0)


def _units(units, tables, probs) -> dict:
    """g in the data's own units, so that Fr = u / sqrt(g_eff h [cos theta])."""
    from ..._load import LENGTH_UNITS_M, VELOCITY_UNITS_MS

    length = units.get("length", "d")
    units["length"] = length
    if length == "d":
        vel = units.setdefault("velocity", "sqrt(g d)")
        if vel not in ("sqrt(g d)", "arbitrary"):
            probs.add(f"key units.velocity: velocities in {vel!r} with lengths in bead diameters "
                      "need the bead size: give units.length in mm or m, or velocities in 'sqrt(g d)'")
        if "g" in units and units["g"] != 1.0:
            probs.add("key units.g: with lengths in d and velocities in sqrt(g d), g = 1 by definition")
        units["g_eff"] = 1.0
    else:
        vel = units.setdefault("velocity", "m/s")
        if vel == "sqrt(g d)":
            probs.add(f"key units.velocity: 'sqrt(g d)' goes with lengths in 'd', not {length!r}")
            return units
        g = units.setdefault("g", 9.81)
        units["g_eff"] = None if vel == "arbitrary" else g * LENGTH_UNITS_M[length] / VELOCITY_UNITS_MS[vel] ** 2
    if units.get("g_eff") is None and "flow" in tables:
        probs.add("key units.velocity: a flow table needs a velocity unit (the Froude number is "
                  "dimensionless), not 'arbitrary'")
    return units


def _geometry(table, units, probs) -> None:
    """Plausibility of an incline table's angles and thicknesses in the scene's units: exit 2
    where the numbers are surely in another unit (angles that are all radians, layers thinner
    than half a grain), a note where they are only unusual (see the constants above)."""
    th = table.columns.get("theta_deg")
    if th is not None and len(th):  # (angles all below ANGLE_RADIANS: refused in prepare_table)
        lo, hi = ANGLE_PLAUSIBLE
        odd = (th < lo) | (th > hi)
        if odd.any():
            table.notes.append(f"{table.name}: {int(odd.sum())} row(s) with an angle outside {lo:g}-{hi:g} "
                               f"degrees (from {np.min(th):g} to {np.max(th):g}), where steady dense flow is "
                               f"unusual: check {safe(table.sources.get('theta_deg', 'theta_deg'))}")
    bd = 1.0 if units.get("length", "d") == "d" else units.get("bead_diameter")
    if bd is None:
        return
    unit = units.get("length", "d")
    for col in ("h", "h_stop", "h_start"):
        h = table.columns.get(col)
        if h is None or not len(h):
            continue
        grains = h / float(bd)
        thin, thick = THICKNESS_GRAINS
        if col == "h" and np.min(grains) < thin:  # (h_stop -> 0 at mu_2: thin deposits are physical)
            i = int(np.argmin(grains))
            f, r = table.where(i)
            probs.add(f"thickness {h[i]:g} {unit} is {grains[i]:.3g} grain diameters (bead_diameter = {bd:g} "
                      f"{unit}), thinner than half a grain: check units.length and units.bead_diameter",
                      file=f, row=r, **table.named(col))
        elif np.max(grains) > thick:
            table.notes.append(f"{table.name}: column {safe(table.sources.get(col, col))} reaches "
                               f"{np.max(grains):,.0f} grain diameters (bead_diameter = {bd:g} {unit}); "
                               f"dense-flow layers are rarely more than {thick:,.0f}: check units.length and "
                               "units.bead_diameter")


def _stop_below(stop, theta) -> np.ndarray:
    """For every angle in ``theta``: the median h_stop of the ``stop`` table at its nearest
    angle at or above it (NaN where the table has no angle that steep): at most the h_stop at
    that angle, as h_stop falls with the angle."""
    ts, hs = stop.columns["theta_deg"], stop.columns["h_stop"]
    angles = np.unique(ts)
    at = np.searchsorted(angles, theta, side="left")
    medians = np.array([np.median(hs[ts == a]) for a in angles] + [np.nan])
    return medians[at]


def _thickness_vs_stop(tables, units, probs) -> None:
    """Flowing thicknesses against the h_stop table (:data:`THICKNESS_VS_STOP`)."""
    stop = tables.get("h_stop")
    if stop is None or not stop.n_rows:
        return
    thin, thick = THICKNESS_VS_STOP
    unit = units.get("length", "d")
    stop_col = safe(stop.sources.get("h_stop", "h_stop"))
    for name in ("flow", "profile"):
        t = tables.get(name)
        if t is None or not t.n_rows:
            continue
        bound = _stop_below(stop, t.columns["theta_deg"])
        has = np.isfinite(bound)
        if "u" in t.columns:  # a stopped run (u <= 0) lies at or below its h_stop: not compared
            has &= t.columns["u"] > 0
        if not has.any():
            continue
        h, ratio = t.columns["h"][has], t.columns["h"][has] / bound[has]
        runs = t.profile_id[has] if t.has_ids else np.arange(int(np.sum(has)))
        n_runs = len(set(runs.tolist()))
        thinner = len(set(runs[ratio < 1.0].tolist()))
        col = safe(t.sources.get("h", "h"))
        label = ", ".join(safe(f, 160) for f in t.files)
        hs = stop.columns["h_stop"]
        span = (f"{col} {np.min(h):.4g}-{np.max(h):.4g} {unit}; {stop_col} {np.min(hs):.4g}-"
                f"{np.max(hs):.4g} {unit}")
        if np.all(ratio < 1.0 / thin):
            probs.add(f"every flowing run of table {name!r} compared with the h_stop table ({n_runs} run(s) "
                      f"with an h_stop measured at an angle as steep or steeper) is more than {thin:g} times "
                      f"thinner than that h_stop ({span}): a layer thinner than "
                      "h_stop does not flow, so the two tables' thicknesses are surely in different units: "
                      "check both columns' units (units.length is for both)", file=label, **t.named("h"))
        elif np.any(ratio < 1.0):
            t.notes.append(f"{name}: {thinner} of {n_runs} run(s) thinner than the h_stop measured at an "
                           f"angle as steep or steeper (down to {np.min(ratio):.3g} h_stop; {span}), where a "
                           "layer would stop: check the two tables' units")
        elif np.all(ratio > thick):
            t.notes.append(f"{name}: every run compared ({n_runs}) is more than {thick:g} times thicker than the "
                           "h_stop measured at "
                           f"an angle as steep or steeper ({span}); dense flows run 1-30 h_stop: check the "
                           "two tables' units")


class Incline(SceneKind):
    name = "incline"
    description = "an inclined plane: flow rule, h_stop and h_start curves, velocity profiles"
    tables = {"flow": TableSpec("incline_flow", "u", "u_err", ("theta_deg", "h", "u")),
              "h_stop": TableSpec("h_stop", "h_stop", "h_stop_err", ("theta_deg",)),
              "h_start": TableSpec("h_start", "h_start", "h_start_err", ("theta_deg",)),
              "profile": TableSpec("profile", "v", "v_err", ("theta_deg", "h", "z"), (0.05, "auto"),
                                   unique_by=("theta_deg", "h", "z"))}
    keys = {"xi_family": None, "froude": None, "angle_factor": None, "flow_rule": None,
            "h_start_law": None, "profile_xi": None}
    options = {"base_slip": None, "solid_fraction": None}

    def check_units(self, units, tables, probs):
        return _units(units, tables, probs)

    def prepare_table(self, table, units, probs):
        """Angles in degrees, and profile rows inside the flowing layer 0 <= z <= h."""
        label = ", ".join(safe(f, 160) for f in table.files)
        th = table.columns.get("theta_deg")
        if th is not None and len(th) and np.all(np.abs(th) < ANGLE_RADIANS):
            probs.add(f"every angle is below {ANGLE_RADIANS:g} (largest {np.max(th):g}): these read as "
                      "radians (pi/2 = 1.571); the column is in degrees (theta_deg = degrees(theta))",
                      file=label, **table.named("theta_deg"))
            return None
        if table.kind != "profile":
            return table
        inside = (table.columns["z"] >= 0) & (table.columns["z"] <= table.columns["h"])
        if not inside.any():
            probs.add(f"no row of table {table.name!r} lies inside the flowing layer 0 <= z <= h "
                      "(check that z is the height above the base, in the unit of h)", file=label)
            return None
        if (~inside).any():
            table.notes.append(f"{table.name}: {int((~inside).sum())} row(s) with z < 0 or z > h (outside "
                               "the flowing layer) dropped")
            table = table.subset(inside)
        return table

    def check_table(self, table, units, probs):
        from ..._load import _profiles, no_flow

        if table.kind == "profile":
            label = ", ".join(safe(f, 160) for f in table.files)
            for pid, idx in _profiles(table):
                for c in ("theta_deg", "h"):
                    if len(np.unique(table.columns[c][idx])) > 1:
                        probs.add(f"profile {safe(pid)!r}: the column must be constant within a profile "
                                  f"(found {len(np.unique(table.columns[c][idx]))} values); give each "
                                  "profile its own profile_id", file=label, **table.named(c))
                no_flow(table, pid, table.columns["v"][idx], "v", probs)
        _geometry(table, units, probs)

    def check_tables(self, tables, units, probs):
        _thickness_vs_stop(tables, units, probs)

    def plan(self, scene, fidelity=None):
        from . import _model as _incline

        return _incline.plan(scene)

    def fit(self, scene, plan, *, options, progress):
        from . import _model as _incline

        return _incline.fit(scene, plan, options, progress)

    def simulate(self, scene, plan, fidelity=None):
        from . import _model as _incline

        return _incline.simulate(scene, plan)

    def compare(self, scene, plan, *, options):
        from . import _model as _incline

        return _incline.compare(scene, plan, options)

    def figures(self, result, curves):
        from ....plot import _scene

        return _scene._incline_figures(result, curves)


KIND = Incline()


def __getattr__(name):
    # the kind's result settings live with its model (imported when a result is built)
    if name == "InclineSettings":
        from ._model import InclineSettings

        return InclineSettings
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
