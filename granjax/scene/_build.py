"""Typed result pieces from the driver's outcomes, shared by every scene kind."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..fit._stats import goodness_of_fit, interval_rule, quantile, sigma_level
from .._status import Status
from ._load import per_profile
from ._result import Estimate, Frame, Quantity, Settings, Statistics, TableSummary

__all__ = ["estimates", "correlation", "statistics", "result_of_fit", "gof_notes", "batch_statistics", "quantity", "table_info",
           "STATUS_RANK", "profile_rows", "with_user_columns", "per_run_columns", "length_of",
           "physical_length"]

STATUS_RANK = {s.value: s.rank for s in Status}


def _f(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _quantiles(outcome) -> tuple[float, float]:
    """The 68.27 % and 95 % interval quantiles: normal with known error bars, Student-t with
    the fit's degrees of freedom where an error scale is estimated (granjax.fit._stats)."""
    dof = None if outcome.absolute_sigma else outcome.dof
    return quantile(sigma_level(1.0), dof), quantile(0.95, dof)


def estimates(outcome, length=None) -> dict:
    """Every parameter as an :class:`Estimate`; ``length = (bead diameter, unit)``: a parameter
    in layers gets its value and error in that unit too."""
    out = {}
    q68, q95 = _quantiles(outcome)
    for name, spec in outcome.problem.specs.items():
        err = outcome.stderr.get(name, math.nan) if spec.vary else math.nan
        reason = outcome.reasons.get(name, "") if spec.vary else ""
        if spec.vary and not math.isfinite(err) and not reason:
            reason = "no error bar (singular covariance)"
        v = float(outcome.values[name])
        ok = math.isfinite(err) and math.isfinite(q95)
        out[name] = Estimate(name=name, value=v, stderr=_f(err),
                             min=spec.min, max=spec.max, vary=spec.vary, unit=spec.unit, doc=spec.doc,
                             reason=reason, ci68=(v - q68 * err, v + q68 * err) if ok else None,
                             ci95=(v - q95 * err, v + q95 * err) if ok else None,
                             **_in_length(v, err, spec.unit, length))
    return out


def length_of(units: dict):
    """``(bead diameter, unit)`` where ``units`` (a scene's, or a result's ``options.units``) name
    a physical length unit and the bead diameter, else None (lengths in layers only)."""
    length = physical_length(units)
    return length if length is not None and length[0] is not None else None


def physical_length(units: dict):
    """``(bead diameter or None, unit)`` where ``units`` name a physical length unit (``mm``, not
    ``d``), else None: what :func:`estimates` and :func:`profile_rows` need to give every
    length-like value in that unit (a value in layers times the bead diameter, one already in
    the unit as it is)."""
    if units.get("length", "d") not in ("d", None):
        bd = units.get("bead_diameter")
        return (float(bd) if bd else None), units["length"]
    return None


def _in_length(value, err, unit, length) -> dict:
    """``value_length``, ``stderr_length`` and ``length_unit`` of a value in ``unit``, where it
    is a length and ``length = (bead diameter or None, unit)`` names the scene's length unit: in
    layers times the bead diameter, already in that unit as it is; else nothing."""
    if length is None:
        return {}
    factor, lunit = length
    if unit == lunit:
        factor = 1.0
    elif unit != "layers" or factor is None:
        return {}
    return {"value_length": value * factor, "stderr_length": _f(err * factor) if math.isfinite(err) else None,
            "length_unit": lunit}


def _gof(chi2, dof, absolute_sigma, scaled):
    if chi2 is None or dof is None:
        return None, "not tested: no finite chi2", None
    return goodness_of_fit(float(chi2), int(dof), absolute_sigma=absolute_sigma, scaled_by_option=scaled)


def gof_notes(stats: Statistics | None) -> list:
    """The note of an implausible goodness of fit (none where it is plausible)."""
    if stats is None or stats.chi2 is None or stats.dof is None:
        return []
    note = goodness_of_fit(stats.chi2, stats.dof, absolute_sigma=bool(stats.absolute_sigma))[2]
    return [note] if note else []


def correlation(outcome) -> dict | None:
    return correlation_of(outcome.covariance, outcome.free)


def correlation_of(covariance, free) -> dict | None:
    """``{a: {b: corr}}`` of the free parameters from their covariance (None where no parameter
    is free; a NaN entry as None)."""
    free = list(free)
    if not free:
        return None
    cov = np.asarray(covariance, float)
    sd = np.sqrt(np.abs(np.diag(cov)))
    with np.errstate(invalid="ignore", divide="ignore"):
        c = cov / np.outer(sd, sd)
    return {a: {b: (float(c[i, j]) if np.isfinite(c[i, j]) else None) for j, b in enumerate(free)}
            for i, a in enumerate(free)}


def _scaled_by_option(outcomes) -> bool:
    return any(b.rule.scale_errors for o in outcomes for b in o.problem.blocks)


def statistics(outcome) -> Statistics:
    p, verdict, _ = _gof(_f(outcome.chi2), int(outcome.dof), outcome.absolute_sigma,
                         _scaled_by_option([outcome]))
    return Statistics(chi2=_f(outcome.chi2), dof=int(outcome.dof), n_points=int(outcome.n_points),
                      n_free=int(outcome.n_free), redchi=_f(outcome.redchi), aic=_f(outcome.aic),
                      bic=_f(outcome.bic), converged=outcome.converged, status=outcome.status,
                      message=outcome.message, n_steps=int(outcome.n_steps),
                      absolute_sigma=outcome.absolute_sigma, gof_p_value=p, gof=verdict,
                      intervals="ci68/ci95 = value +- q stderr, " + interval_rule(outcome.absolute_sigma,
                                                                                   outcome.dof),
                      chi2_raw=_f(outcome.chi2_raw))


def batch_statistics(outcomes) -> Statistics:
    worst = max(outcomes, key=lambda o: STATUS_RANK[o.status]).status
    n_ok = sum(o.converged for o in outcomes)
    chi2 = sum(o.chi2 for o in outcomes)
    dof = sum(o.dof for o in outcomes)
    absolute = all(o.absolute_sigma for o in outcomes)
    p, verdict, _ = _gof(_f(chi2), int(dof), absolute, _scaled_by_option(outcomes))
    return Statistics(chi2=_f(chi2), dof=int(dof), n_points=int(sum(o.n_points for o in outcomes)),
                      n_free=int(sum(o.n_free for o in outcomes)), redchi=_f(chi2 / dof) if dof > 0 else None,
                      aic=_f(sum(o.aic for o in outcomes)), bic=_f(sum(o.bic for o in outcomes)),
                      converged=n_ok == len(outcomes), status=worst,
                      message=f"{n_ok} of {len(outcomes)} profile fits converged",
                      n_steps=int(max(o.n_steps for o in outcomes)),
                      absolute_sigma=absolute, gof_p_value=p,
                      gof=(verdict + " (all profiles together)") if p is not None else verdict,
                      intervals="profiles.csv: value +- q *_err, " + (
                          interval_rule(True, 0) if absolute else
                          "Student-t quantiles with each profile's degrees of freedom (error scale estimated)"),
                      chi2_raw=_f(sum(o.chi2_raw for o in outcomes)))


def quantity(outcome, pair, name, *, unit="", doc="", length=None) -> Quantity:
    """One of ``outcome``'s quantities, its ``(value, error)`` ``pair``, as a Quantity;
    ``length = (factor, unit)`` adds its value in a physical length unit."""
    v, s = pair
    v, s = _f(np.asarray(v)), _f(np.asarray(s))
    if s == 0.0 and any("at bound" in r for r in outcome.reasons.values()):
        s = None  # it depends only on parameters held at a bound: no error bar, not a zero one
    if length is None:
        return Quantity(name, v, s, unit, doc)
    factor, lunit = length
    return Quantity(name, v, s, unit, doc, None if v is None else v * factor,
                    None if s is None else s * factor, lunit)


def table_info(scene, outcome_or_outcomes) -> dict:
    """The scene's tables by name (:class:`TableSummary`), each fitted one with its
    :class:`ErrorRule` and the error scale the fit estimated for it."""
    outs = outcome_or_outcomes if isinstance(outcome_or_outcomes, list) else [outcome_or_outcomes]
    out = {}
    for name, t in scene.tables.items():
        block = next((b for b in outs[0].problem.blocks if b.table == name), None)
        rule = None if block is None else block.rule
        scales = [o.scales.get(name) for o in outs if o.scales.get(name) is not None] if rule else []
        if scales:
            rule = dataclasses.replace(
                rule, scale=scales[0] if len(scales) == 1 else None,
                scale_range=(min(scales), max(scales)) if len(scales) > 1 else None,
                rule=rule.rule + (f"; scaled by the maximum-likelihood factor {scales[0]:.4g}" if len(scales) == 1
                                  else "; scaled per profile by the maximum-likelihood factor"))
        out[name] = _table_entry(t, rule)
    return out


def _table_entry(t, errors=None):
    """A table's provenance (:class:`TableSummary`), with its error rule where it was fitted."""
    return TableSummary(kind=t.kind, files=tuple(t.files), n_rows=t.n_rows, n_profiles=t.n_profiles,
                        comment_lines=t.comment_lines, notes=tuple(t.notes), errors=errors)


def profile_rows(ids, outcomes, extra=None, *, length=None, units=None) -> Frame:
    """One row per profile: status, values and errors of every parameter, derived quantity and
    observable, and the statistics. With ``length`` (:func:`physical_length` of the scene's
    units), a length-like column ``X`` (a parameter whose unit is layers or the scene's length
    unit; a quantity whose unit in ``units``, name -> unit, is) is followed by ``X_length`` and
    ``X_length_err`` in the scene's length unit, as a single profile's ``value_length`` and
    ``stderr_length`` in result.json."""
    cols: dict = {"profile_id": np.asarray([str(i) for i in ids], dtype=object)}
    if extra:
        cols.update(extra)
    cols["status"] = np.asarray([o.status for o in outcomes], dtype=object)
    cols["n_points"] = np.asarray([o.n_points for o in outcomes])

    def put(name, unit, values, errs):
        cols[name], cols[name + "_err"] = np.asarray(values, float), np.asarray(errs, float)
        conv = [_in_length(v, e, unit, length) for v, e in zip(cols[name], cols[name + "_err"])]
        if conv and conv[0]:
            cols[name + "_length"] = np.asarray([c["value_length"] for c in conv], float)
            cols[name + "_length_err"] = np.asarray([math.nan if c["stderr_length"] is None else c["stderr_length"]
                                                     for c in conv], float)

    for k, spec in outcomes[0].problem.specs.items():
        put(k, spec.unit, [o.values[k] for o in outcomes], [o.stderr.get(k, math.nan) for o in outcomes])
    for group in ("derived", "obs"):
        for name in getattr(outcomes[0].quantities, group):
            if name in cols:
                continue
            pairs = [getattr(o.quantities, group)[name] for o in outcomes]
            put(name, (units or {}).get(name, ""), [float(np.asarray(v)) for v, _ in pairs],
                [float(np.asarray(s)) for _, s in pairs])
    for stat in ("chi2", "dof", "redchi", "aic", "bic"):
        cols[stat] = np.asarray([getattr(o, stat) for o in outcomes], float)
    # per profile: P(chi2_dof >= chi2) where its error bars are known (empty where estimated)
    cols["gof_p_value"] = np.asarray([_gof(_f(o.chi2), int(o.dof), o.absolute_sigma, False)[0]
                                      if o.absolute_sigma else math.nan for o in outcomes], float)
    cols["converged"] = np.asarray([o.converged for o in outcomes], bool)
    return Frame(cols)


#: suffix of a user column whose name granjax also writes, with other values
USER_SUFFIX = "_data"


def _same(a, b) -> bool:
    try:
        return bool(np.array_equal(np.asarray(a, float), np.asarray(b, float), equal_nan=True))
    except (TypeError, ValueError):
        return bool(np.array_equal(np.asarray(a).astype(str), np.asarray(b).astype(str)))


def with_user_columns(frame: Frame, table, rows=None, *, check=None) -> Frame:
    """``frame`` (rows: the canonical rows ``rows`` of ``table``, all of them by default) with the
    user's own columns of those rows appended, under the file's names and as read: positions in
    the user's unit (``y_mm``), run ids as written, any other column passed through untouched.
    A user column granjax writes under the same name with the same values is not repeated (an
    ``n`` or ``v`` column read as is); one with other values gets the suffix ``_data``.
    ``check``: a canonical column that ``frame`` holds too, compared row by row first (the frame
    is returned unchanged unless its rows are those rows)."""
    rows = np.arange(table.n_rows) if rows is None else np.asarray(rows)
    if not table.user or len(frame) != len(rows):
        return frame
    if check is not None and not np.array_equal(np.asarray(frame[check], float), table.columns[check][rows]):
        return frame
    cols = dict(frame.columns)
    for name, values in table.user.items():
        values = np.asarray(values)[rows]
        if name in cols:
            if _same(cols[name], values):
                continue
            name = name + USER_SUFFIX
            if name in cols:
                continue
        cols[name] = values
    return Frame(cols)


def per_run_columns(ids, tables, taken) -> dict:
    """The user's columns that hold one value per profile (a wall speed, a run label, a date), in
    every table with a profile_id: ``{name: values in the order of ids}``, for profiles.csv; a
    name in ``taken`` (granjax's own columns, name -> values) is not repeated where granjax's
    column has the same values (a run's angle or thickness read as is), and gets the suffix
    ``_data`` where it has others (as :func:`with_user_columns` does for the data tables)."""
    out: dict = {}
    for t in tables:
        if not t.has_ids or not t.user:
            continue
        for name, values in t.user.items():
            values = np.asarray(values)
            col = name + USER_SUFFIX if name in taken else name
            if col in out:
                continue
            per, _ = per_profile(t, name, ids)
            if per is None:
                continue
            per = _numeric(np.asarray(per, dtype=object if values.dtype == object else values.dtype))
            if name in taken and _same(taken[name], per):
                continue
            out[col] = per
    return out


def _numeric(values: np.ndarray) -> np.ndarray:
    """A per-run column as numbers where every entry is one (``"10"`` read from a CSV file: 10
    in profiles.csv and result.json, not the string ``"10"``), integers where every entry is
    written as one; else as read (a date, a label, or run numbers with leading zeros, ``007``)."""
    if values.dtype != object:
        return values
    from ._tables import to_float

    vals, bad, missing = to_float(values)
    texts = [str(v).strip().lstrip("+-") for v in values]
    if bad.any() or missing.any() or any(len(t) > 1 and t[0] == "0" and t[1].isdigit() for t in texts):
        return values
    if all(t.isdigit() and abs(v) < 2 ** 53 for t, v in zip(texts, vals)):
        return vals.astype(np.int64)
    return vals


def result_of_fit(scene, fit, *, model: str, curves=None, observables=None, notes=()) :
    """The :class:`~granjax.scene.SceneResult` of one :func:`granjax.fit.least_squares` fit of
    a scene (what a plugin kind's :meth:`~granjax.scene.SceneKind.fit` returns): its parameters
    as :class:`Estimate` s with their intervals, its :class:`Statistics` (status from the one
    :class:`~granjax.Status`), the tables' provenance, ``curves`` (name -> :class:`Frame`,
    written as ``<name>.csv``) and ``observables`` (name -> :class:`Quantity`)."""
    from .._status import AT_BOUND, of_fit
    from ._result import SceneResult

    codes = np.asarray(fit.reason_codes)
    at_bound = bool(np.any(codes & AT_BOUND))
    status = of_fit(bool(fit.converged), at_bound)
    absolute = bool(fit.absolute_sigma)
    chi2, dof = _f(fit.chi2), int(fit.dof)
    ci68, ci95 = fit.interval(sigma_level(1.0)), fit.interval(0.95)
    bounds = dict(zip(fit.names, fit.bounds)) if fit.bounds else {}
    params = {}
    for name in fit.names:
        err = _f(fit.stderr[name])
        lo, hi = bounds.get(name) or (None, None)
        params[name] = Estimate(name=name, value=float(fit.values[name]), stderr=err, min=lo, max=hi,
                                vary=name in fit.param_names, reason=fit.stderr_reason[name],
                                ci68=ci68[name] if err is not None else None,
                                ci95=ci95[name] if err is not None else None)
    p, verdict, note = _gof(chi2, dof, absolute, False)
    stats = Statistics(chi2=chi2, dof=dof, n_points=int(fit.ndata), n_free=fit.nfree, redchi=_f(fit.redchi),
                       aic=_f(fit.aic), bic=_f(fit.bic), converged=status.ok, status=status.value,
                       message=str(fit.message), n_steps=int(fit.n_steps), absolute_sigma=absolute,
                       gof_p_value=p, gof=verdict, intervals="ci68/ci95 = value +- q stderr, "
                       + interval_rule(absolute, dof), chi2_raw=chi2)
    tables = {name: _table_entry(t) for name, t in scene.tables.items()}
    return SceneResult(scene=scene.kind, scene_file=None if scene.path is None else str(scene.path),
                       title=scene.title, operation="fit", model=model, parameters=params, derived={},
                       observables=dict(observables or {}),
                       correlation=correlation_of(fit.covariance, fit.param_names), statistics=stats,
                       options=Settings(units=dict(scene.units)), tables=tables,
                       notes=[*notes, *scene.notes, *([note] if note else [])],
                       curves=dict(curves or {}))
