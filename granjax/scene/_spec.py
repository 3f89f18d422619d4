"""The pieces every scene kind declares: parameters, data blocks, error model (no JAX).

A scene kind is a small declarative spec (``kinds/couette/_model.py``, ``kinds/incline/_model.py``): which parameters
its tables constrain (:class:`ParamSpec`: start hint from the data, bounds, unit, meaning), its
data as :class:`Block` s (one per table: inputs, values, one-sigma errors, whether their common
scale is estimated), a pure JAX model that predicts every block, derived quantities and curves.
The one driver (``_driver.py``) does the rest for all kinds.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .._text import safe
from ._load import Problems, Table, did_you_mean
from ._kind import table_spec
from ._result import ErrorRule

__all__ = ["ParamSpec", "Block", "merge_parameters", "sigmas", "bucket"]


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """A model parameter: start value (a hint from the data, or the scene's), bounds, whether it
    varies, its unit and meaning. Bounds are fixed per scene kind (not taken from the data), so
    that one compiled program serves every data set of a kind."""

    name: str
    value: float
    min: float | None = None
    max: float | None = None
    vary: bool = True
    unit: str = ""
    doc: str = ""

    def with_value(self, value: float) -> "ParamSpec":
        lo = -math.inf if self.min is None else self.min
        hi = math.inf if self.max is None else self.max
        return dataclasses.replace(self, value=float(np.clip(value, lo, hi)))


def merge_parameters(defaults: dict, given: dict, label: str, *, context: str, n_points=None,
                     points_of="", extra_known=()) -> dict:
    """The scene's ``[parameters]`` merged into the kind's defaults, every problem collected.

    A name no table constrains is an error with a did-you-mean; bounds and start values are
    checked; with ``n_points`` there must be more data points than free parameters."""
    probs = Problems(f"scene {label}")
    out = dict(defaults)
    known = list(defaults) + list(extra_known)
    for name, spec in given.items():
        if name in extra_known:
            continue
        if name not in defaults:
            probs.add(f"key parameters.{safe(name)}: no table of this scene constrains {safe(name)!r}"
                      f"{did_you_mean(name, known)} ({context} the parameters are "
                      f"{', '.join(known) or 'none'}); remove it or add the table that measures it")
            continue
        base = defaults[name]
        if isinstance(spec, dict):
            out[name] = dataclasses.replace(base, value=float(spec["value"]), min=spec.get("min", base.min),
                                            max=spec.get("max", base.max), vary=bool(spec.get("vary", True)))
        else:
            out[name] = dataclasses.replace(base, value=float(spec), vary=True)
    for name, p in out.items():
        lo = -math.inf if p.min is None else p.min
        hi = math.inf if p.max is None else p.max
        if not math.isfinite(p.value):
            probs.add(f"key parameters.{name}: value must be finite")
        elif not lo < hi:
            probs.add(f"key parameters.{name}: min = {lo:g} must be below max = {hi:g}")
        elif not lo <= p.value <= hi:
            probs.add(f"key parameters.{name}: value {p.value:g} is outside its bounds [{lo:g}, {hi:g}]")
    if n_points is not None:
        n_free = sum(p.vary for p in out.values())
        if n_points <= n_free:
            probs.add(f"{n_points} data points{points_of} for {n_free} free parameters: at least "
                      f"{n_free + 1} are needed")
        if n_free == 0:
            probs.add("every parameter is fixed (vary = false): nothing to fit; `granjax simulate` "
                      "evaluates the model at these values")
    probs.raise_if_any()
    return out


@dataclasses.dataclass(frozen=True)
class Block:
    """One table's data in the residual vector: ``x`` the model inputs (arrays by name),
    ``y`` the measured values, ``sigma`` their one-sigma errors, ``estimated`` whether the
    errors came from the error rule (their common scale is then estimated from the scatter),
    ``rule`` how the errors were made (for result.json), ``index`` the canonical rows used,
    ``pad_to`` the rows its table had before a ``keep`` filter (the block is padded to that
    size's bucket, so the filter does not change the compiled program; 0: its own size)."""

    table: str
    x: dict
    y: np.ndarray
    sigma: np.ndarray
    estimated: bool
    rule: ErrorRule
    index: np.ndarray
    pad_to: int = 0

    @property
    def n(self) -> int:
        return int(len(self.y))


def sigmas(table: Table, rows: np.ndarray | None = None, *, scale_errors: bool = False) -> tuple[np.ndarray, ErrorRule]:
    """One-sigma errors of a table's values (canonical rows ``rows``) and the rule used.

    With an error column: those errors (their scale is known). Without one, the documented rule
    ``sigma = sqrt((relative |value|)^2 + floor^2)`` with the table's ``error_model`` (defaults:
    velocity tables relative 0.05 and ``floor = "auto"`` = 1.4826 x median |value| of the deepest
    quarter of each profile (at least 3 points; Couette: largest n; incline profiles: smallest
    z), so the deep creeping layers set the noise level; incline ``u``, ``h_stop``, ``h_start``
    relative 0.05, floor 0; density equal weights, ``floor = "scatter"`` = 1.4826 x median
    |difference of successive values| / sqrt(2) of each profile, ordered by depth: the point-to-
    point noise, which a smooth profile barely changes); the errors then only weight the points
    and their common scale is estimated from the scatter (reported as ``scale``). With an
    ``auto`` floor and one profile the fit then refines the weights from its own model
    (``rule.refine``, :func:`granjax.scene._driver._refined`). The scatter
    floor only sets the first fit's weights (the scale estimate replaces its size), but a floor
    of the right size matters there: with a floor of 1 a density table weighs ~1e-3 of its
    proper weight against a velocity table in the joint fit's multistart, whose choice and
    stopping point then ignore the density. The floors are computed on the canonical rows, so
    they do not depend on the order of the file.

    ``scale_errors`` (the scene's ``[options] scale_errors``, ``granjax fit --scale-errors``):
    an error column's errors too only weight the points, and their common scale is estimated
    from the scatter (the covariance rescaled by the reduced chi-square), which the rule says.
    """
    rows = np.arange(table.n_rows) if rows is None else np.asarray(rows)
    spec = table_spec(table.kind)
    col, vcol = spec.error, spec.value
    if col in table.columns:
        if scale_errors:
            return table.columns[col][rows].astype(float), ErrorRule(
                f"column {col}, its common scale estimated from the scatter (scale_errors = true)",
                absolute_sigma=False, scale_errors=True)
        return table.columns[col][rows].astype(float), ErrorRule(f"column {col}", absolute_sigma=True)
    positions = {k: table.columns[k][rows] for k in ("n", "z") if k in table.columns}
    return rule_sigmas(table.kind, table.columns[vcol][rows].astype(float), positions, table.profile_id[rows],
                       table.error_model)


def rule_sigmas(kind: str, signed: np.ndarray, positions: dict, profile_id, error_model) -> tuple[np.ndarray, ErrorRule]:
    """The error rule of :func:`sigmas` (a table without an error column) on arrays: the values
    ``signed`` of a table of ``kind``, its position columns (``n`` and/or ``z``, canonical rows),
    profile ids and ``error_model``. The parametric bootstrap applies it to each draw again, so
    that its statistics include the weights' own noise (:mod:`granjax.scene._shared_lambda`)."""
    em = dict(error_model or {})
    spec = table_spec(kind)
    d_rel, d_floor = spec.rule
    col, vcol = spec.error, spec.value
    rel = float(em.get("relative", d_rel))
    floor = em.get("floor", d_floor)
    if floor not in ("auto", "scatter") and rel == 0 and float(floor) == 0:
        floor = 1.0
    vals = np.abs(signed)
    pid = np.asarray(profile_id)
    refine = {}
    if floor == "scatter":
        floors = np.zeros_like(vals)
        depth = positions["n"] if "n" in positions else np.arange(len(vals), dtype=float)
        for p in sorted(set(pid.tolist())):
            idx = np.flatnonzero(pid == p)
            idx = idx[np.argsort(depth[idx], kind="stable")]
            f = 1.4826 * float(np.median(np.abs(np.diff(signed[idx])))) / math.sqrt(2.0) if len(idx) > 1 else 0.0
            if not f > 0:
                f = 1e-3 * float(np.max(vals[idx])) or 1.0
            floors[idx] = f
        sig = np.sqrt((rel * vals) ** 2 + floors ** 2)
        uniq = sorted(set(float(f"{x:.4g}") for x in floors))
        floor_desc = uniq[0] if len(uniq) == 1 else uniq
        rule = (f"no {col} column: sigma = sqrt(({rel:g} |{vcol}|)^2 + floor^2), floor = 1.4826 "
                f"median|successive differences of {vcol}|/sqrt(2) = "
                f"{floor_desc if len(uniq) < 6 else f'{len(uniq)} values'}")
    elif floor == "auto":
        floors = np.zeros_like(vals)
        depth = (positions["n"] if "n" in positions else -positions["z"] if "z" in positions else
                 np.zeros(len(vals)))
        for p in sorted(set(pid.tolist())):
            idx = np.flatnonzero(pid == p)
            idx = idx[np.argsort(depth[idx], kind="stable")]
            deep = idx[-max(3, len(idx) // 4):]
            f = 1.4826 * float(np.median(vals[deep]))
            if not f > 0:
                f = 1e-3 * float(np.max(vals[idx])) or 1e-12
            floors[idx] = f
        sig = np.sqrt((rel * vals) ** 2 + floors ** 2)
        uniq = sorted(set(float(f"{x:.4g}") for x in floors))
        floor_desc = uniq[0] if len(uniq) == 1 else uniq
        rule = (f"no {col} column: sigma = sqrt(({rel:g} |{vcol}|)^2 + floor^2), floor = 1.4826 "
                f"median|{vcol}| of the deepest quarter = {floor_desc if len(uniq) < 6 else f'{len(uniq)} values'}")
        if len(set(pid.tolist())) == 1 and rel > 0:
            # one profile: the fit refines these weights from its own model (scene._driver._refined)
            refine = {"refine": True, "floor_value": float(floors[0])}  # ErrorRule's fields
    else:
        sig = np.sqrt((rel * vals) ** 2 + float(floor) ** 2)
        floor_desc = float(floor)
        rule = f"no {col} column: sigma = sqrt(({rel:g} |{vcol}|)^2 + {float(floor):g}^2)"
    bad = ~(sig > 0)
    if bad.any():
        sig = np.where(bad, np.min(sig[~bad]) if (~bad).any() else 1.0, sig)
    return sig, ErrorRule(rule, absolute_sigma=False, relative=rel,
                          floor=tuple(floor_desc) if isinstance(floor_desc, list) else floor_desc, **refine)


def bucket(n: int, smallest: int = 8) -> int:
    """Padded size of ``n`` rows: the next power of two, at least ``smallest`` (a new table size
    compiles again only when it changes bucket)."""
    return max(smallest, 1 << max(int(n) - 1, 0).bit_length())
