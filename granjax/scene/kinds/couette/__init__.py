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
#: a Couette profile whose far half's median velocity is this many times its near half's is
#: measured from the wrong wall (exit 2)
RISE_FACTOR = 2.0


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
        if units["length"] != "d" and np.max(y) < bd:
            probs.add(f"the bead diameter {bd:g} {units['length']} is larger than the whole profile "
                      f"(y reaches {np.max(y):g} {units['length']}): check units.bead_diameter and "
                      "units.length", file=label)
            return None
        n = y / bd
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
                probs.add(f"table {table.name!r}{where}: the velocity rises away from the moving wall "
                          f"(median v {rise[0]:.4g} at layers n <= {rise[2]:g}, {rise[1]:.4g} beyond): "
                          "the model's n = 0 is the layer at the moving wall. Are the positions "
                          f"measured from the other wall? Then give data.{table.name}.y = {{ column = "
                          "\"<your column>\", wall_at = <the moving wall's position> }} (n = |wall_at - "
                          "y| / bead_diameter)", file=files, column="v")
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
