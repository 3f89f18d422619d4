"""The Couette scene kind: velocity and density profiles of a shear cell across grain layers
(docs/physics.md §1). Model, plan and result: :mod:`granjax.scene.kinds.couette._model`."""

from __future__ import annotations

import numpy as np

from ...._text import safe
from ..._kind import SceneKind, TableSpec

#: a Couette profile deeper than this many layers (positions / bead_diameter) is refused: the
#: bead diameter is surely in another unit than the positions
LAYERS_IMPLAUSIBLE = 2_000
#: deeper than this, a note
LAYERS_SUSPICIOUS = 500
#: a Couette table whose positions span fewer layers than this (y / bead_diameter, deepest minus
#: shallowest) is refused: the model is a recursion over layers with three parameters per table
#: (velocity: log_v0, lam, lam_star; density: rho_cp, a, lam), and fewer than three layers of
#: decay cannot fix lam (1.9 layers fitted lam = 0.04 layers): the bead diameter is surely in
#: another unit than the positions
LAYERS_TOO_FEW = 3.0
#: a Couette profile whose far half's median velocity is this many times its near half's is
#: measured from the wrong wall (exit 2)
RISE_FACTOR = 2.0


def _layer_span(table) -> float:
    """How many layers a table's rows span (deepest less shallowest n)."""
    n = table.columns["n"]
    return float(np.max(n) - np.min(n)) if len(n) else 0.0


def _rises_away_from_the_wall(n, v) -> tuple[float, float, float] | None:
    """``(median v near, median v far, split n)`` where a Couette profile's velocity rises away
    from the moving wall at n = 0: the median velocity of the layers beyond the median layer is
    more than :data:`RISE_FACTOR` times that of the layers up to it, and the largest velocity
    lies beyond it (the model's velocity decays strictly with n, so a profile measured from the
    moving wall has its large velocities near it; a profile of noise about zero is not flagged).
    None otherwise."""
    if len(n) < 4:
        return None
    split = float(np.median(n))
    near, far = v[n <= split], v[n > split]
    if len(near) == 0 or len(far) == 0:
        return None
    a, b = float(np.median(near)), float(np.median(far))
    rising = b > 0 and b > RISE_FACTOR * max(a, 0.0) and np.max(far) >= np.max(near)
    return (a, b, split) if rising else None


def _other_wall(table, idx, units) -> tuple[str, str]:
    """The advice of a profile that rises away from the moving wall (rows ``idx``), in the
    file's own column and numbers, and granjax's name of the positions' column (``y`` or ``n``):
    count the positions from the other end of the data (the position of its deepest layer), with
    a ``y`` transform that the loader accepts for this table."""
    from ..._tables import to_float

    name, length = table.name, units.get("length", "d")
    layers = "y" not in table.columns  # positions read as layers n, not distances y
    canon = "n" if layers else "y"
    column = safe(table.sources.get(canon, canon))
    if layers:
        raw = table.columns["n"][idx]
    elif table.y_from is not None:
        raw = to_float(np.asarray(table.user[table.sources.get("y", "y")])[idx])[0]
    else:
        raw = table.columns["y"][idx]
    far = float(raw[int(np.argmax(table.columns["n"][idx]))])
    per_bead = " / bead_diameter" if length != "d" and not layers else ""
    if table.y_from is not None:
        wall = float(table.y_from.get("wall_at", 0.0))
        return (f"data.{name}.y counts the layers from {column} = {wall:g} (wall_at), which looks like the "
                f"stationary wall's end: the velocity is largest toward the other end of the data, "
                f"{column} = {far:g}; give wall_at = {far:g} there", canon)
    if layers:
        scale = (f", scale = {float(units['bead_diameter']):g}" if length != "d" and "bead_diameter" in units
                 else "")
        return (f"Are the layers counted from the other wall? Then read them as positions counted from "
                f"the other end of the data: data.{name}.columns = {{ y = \"{column}\" }} and "
                f"data.{name}.y = {{ column = \"{column}\", wall_at = {far:g}{scale} }} (n = |wall_at - "
                f"{column}|)", canon)
    return (f"Are the positions measured from the other wall? Then give data.{name}.y = {{ column = "
            f"\"{column}\", wall_at = {far:g} }} (the other end of the data; n = |wall_at - {column}|"
            f"{per_bead})", canon)


class Couette(SceneKind):
    name = "couette"
    description = "a shear cell: velocity and density profiles across grain layers"
    tables = {"velocity": TableSpec("couette_velocity", "v", "v_err", ("n",), (0.05, "auto")),
              "density": TableSpec("couette_density", "rho", "rho_err", ("n",), (0.0, "scatter"))}
    keys = {"fidelity": None, "lam_link": None}  # None: declared in the package's scene schema
    options = {"wall_at": None, "n_layers": None, "shared_lambda_bootstrap": None}
    fidelities = ("one_sided", "symmetric", "coupled", "auto")

    def check_units(self, units, tables, probs):
        units = super().check_units(units, tables, probs)
        if "g" in units:
            probs.add("key units.g: gravity does not enter the Couette model")
        return units

    def prepare_table(self, table, units, probs):
        """Layers n = y / bead_diameter where the table gives distances y."""
        if "n" in table.columns:
            return table
        label = ", ".join(safe(f, 160) for f in table.files)
        if units["length"] != "d" and "bead_diameter" not in units:
            probs.add(f"distances y are in {units['length']!r}: give units.bead_diameter (the layer "
                      "thickness, in the same unit) to turn them into layers n", file=label)
            return None
        bd = 1.0 if units["length"] == "d" else float(units["bead_diameter"])
        y = table.columns["y"]
        n = y / bd
        table.sources["n"] = table.sources.get("y", "y")  # the layers' column in the file
        deep = float(np.max(n)) if len(n) else 0.0
        if units["length"] != "d" and deep > LAYERS_IMPLAUSIBLE:
            probs.add(f"with units.bead_diameter = {bd:g} {units['length']} the profile is "
                      f"{deep:,.0f} layers deep (y reaches {np.max(y):g} {units['length']}); a shear "
                      f"zone is a few to a few hundred grains: is bead_diameter in {units['length']}, "
                      "the unit of the scene's lengths?", file=label)
            return None
        if units["length"] != "d" and deep > LAYERS_SUSPICIOUS:
            table.notes.append(f"{table.name}: with bead_diameter = {bd:g} {units['length']} the profile "
                               f"spans {deep:,.0f} layers (more than {LAYERS_SUSPICIOUS}): check "
                               "units.bead_diameter")
        frac = np.abs(n - np.round(n))
        if np.all(frac < 1e-6):
            n = np.round(n)
        else:
            table.notes.append(f"{table.name}: distances y are not whole layers; the model is evaluated at "
                               "fractional layer positions n = y / bead_diameter")
        table.columns["n"] = n
        return table

    def check_tables(self, tables, units, probs):
        """A bead diameter that makes the scene's tables span fewer than :data:`LAYERS_TOO_FEW`
        layers (the widest of them: one bead diameter converts them all, and with a shared lam
        the widest table fixes it)."""
        if units["length"] == "d":
            return
        spans = {name: _layer_span(t) for name, t in tables.items() if "y" in t.columns and t.n_rows}
        if not spans or max(spans.values()) >= LAYERS_TOO_FEW * (1 - 1e-9):  # 0.3 / 0.1 is 2.9999999999999996
            return
        name = max(spans, key=spans.get)
        t, bd, unit = tables[name], float(units["bead_diameter"]), units["length"]
        y = t.columns["y"]
        probs.add(f"units.bead_diameter = {bd:g} {unit} makes the table span {spans[name]:.3g} layer(s) "
                  f"({safe(t.sources.get('y', 'y'))} from {np.min(y):g} to {np.max(y):g} {unit})"
                  + (", the bead diameter larger than the whole profile" if np.max(y) < bd else "")
                  + (" (the scene's widest table)" if len(spans) > 1 else "")
                  + f": the model is a recursion over layers and a profile needs at least "
                  f"{LAYERS_TOO_FEW:g} layers to fix lam; check units.bead_diameter and units.length "
                  f"(is bead_diameter in {unit}?)", file=", ".join(safe(f, 160) for f in t.files))

    def check_table(self, table, units, probs):
        """A velocity profile must decay away from the moving wall at n = 0."""
        from ..._load import _profiles, no_flow

        if table.kind != "couette_velocity":
            return
        for pid, idx in _profiles(table):
            v = table.columns["v"][idx]
            where = f" profile {safe(pid)!r}" if pid != "all" else ""
            files = ", ".join(safe(table.files[i], 160) for i in sorted(set(table.file_index[idx])))
            rise = _rises_away_from_the_wall(table.columns["n"][idx], v) if np.any(v > 0) else None
            if rise is not None:
                fix, position = _other_wall(table, idx, units)
                probs.add(f"table {table.name!r}{where}: the velocity rises away from the moving wall "
                          f"(median {safe(table.sources.get('v', 'v'))} {rise[0]:.4g} at layers n <= "
                          f"{rise[2]:g}, {rise[1]:.4g} beyond): the model's n = 0 is the layer at the "
                          f"moving wall. {fix}", file=files, **table.named(position))
            else:
                no_flow(table, pid, v, "v", probs)

    def plan(self, scene, fidelity=None):
        from . import _model as _couette

        return _couette.plan(scene, fidelity)

    def check_posterior(self, scene, plan):
        from ...._errors import DataError

        if plan.multi:
            raise DataError(f"fit_scene: posterior samples one fit, but the Couette scene {scene.label} is a "
                            f"table of {len(plan.ids)} profile(s), each fitted on its own (give one profile "
                            "per scene).")

    def fit(self, scene, plan, *, options, progress):
        from . import _model as _couette

        fits, choices = _couette.fit(scene, plan, options, progress)
        return _couette.result(scene, plan, fits, choices, options)

    def simulate(self, scene, plan, fidelity=None):
        from . import _model as _couette

        return _couette.simulate(scene, plan, fidelity)

    def compare(self, scene, plan, *, options):
        from . import _model as _couette

        return _couette.compare(scene, plan, options)

    def figures(self, result, curves):
        from ....plot import _scene

        if result.profiles is None:
            return _scene._couette_figures(result, curves)
        return [_scene._couette_examples(result, curves), _scene._summary(result)]


KIND = Couette()


def __getattr__(name):
    # the kind's result settings live with its model (imported when a result is built)
    if name == "CouetteSettings":
        from ._model import CouetteSettings

        return CouetteSettings
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
