"""The typed result of a scene fit (what ``granjax fit`` writes as result.json and CSV tables).

Everything is a frozen dataclass with typed fields or a :class:`Frame` (ordered columns of
numpy arrays, written as CSV; ``to_pandas()`` for a notebook). Column names are the constants of
:mod:`granjax.scene._columns`, which the figures read too.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import platform
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .._status import SOLVER_MESSAGES, STATUS_MAX_STEPS, steps_text
from ._output import RESULT_FORMAT, write_output_dir

__all__ = ["Estimate", "Quantity", "Statistics", "Frame", "SceneResult", "FORMAT", "versions", "ErrorRule",
           "TableSummary", "Settings", "FidelityCount"]

FORMAT = RESULT_FORMAT + "2"


def _num(x):
    """A JSON number (None for NaN/inf/None)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def jsonable(x):
    """numpy scalars/arrays, dataclasses and Frames -> JSON-ready builtins (NaN/inf -> None)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return jsonable(x.to_dict() if hasattr(x, "to_dict") else dataclasses.asdict(x))
    if isinstance(x, Frame):
        return x.records()
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return _num(x)
    return x


def versions() -> dict:
    import importlib.metadata as md

    from .. import __version__

    out = {"granjax": __version__, "python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "numpy"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:  # pragma: no cover
            pass
    return out


@dataclasses.dataclass(frozen=True)
class Estimate:
    """A parameter after the fit: value, one-sigma error (None where there is none), bounds,
    whether it varied, unit, meaning, and why an error bar is missing or unreliable."""

    name: str
    value: float
    stderr: float | None
    min: float | None
    max: float | None
    vary: bool
    unit: str = ""
    doc: str = ""
    reason: str = ""
    #: 68.27 % and 95 % confidence intervals ``value +- q stderr`` (``Statistics.intervals``
    #: says which quantiles), None where there is no error bar
    ci68: tuple | None = None
    ci95: tuple | None = None
    #: a length-like parameter (in layers, or already in the scene's physical length unit) in
    #: that unit (``length_unit``) as well
    value_length: float | None = None
    stderr_length: float | None = None
    length_unit: str | None = None

    def to_dict(self) -> dict:
        d = {"value": _num(self.value), "stderr": _num(self.stderr), "min": _num(self.min),
             "max": _num(self.max), "vary": self.vary}
        if self.length_unit is not None:
            d.update({"value_length": _num(self.value_length), "stderr_length": _num(self.stderr_length),
                      "length_unit": self.length_unit})
        if self.ci68 is not None:
            d["ci68"] = [_num(x) for x in self.ci68]
        if self.ci95 is not None:
            d["ci95"] = [_num(x) for x in self.ci95]
        if self.unit:
            d["unit"] = self.unit
        if self.doc:
            d["doc"] = self.doc
        if self.reason:
            d["stderr_reason"] = self.reason
        return d


@dataclasses.dataclass(frozen=True)
class Quantity:
    """A derived quantity or observable with its delta-method error; ``value_length`` and
    ``stderr_length`` in ``length_unit`` where it is a length and the scene has a physical
    length unit."""

    name: str
    value: float | None
    stderr: float | None
    unit: str = ""
    doc: str = ""
    value_length: float | None = None
    stderr_length: float | None = None
    length_unit: str | None = None

    def to_dict(self) -> dict:
        d = {"value": _num(self.value), "stderr": _num(self.stderr)}
        if self.unit:
            d["unit"] = self.unit
        if self.doc:
            d["doc"] = self.doc
        if self.length_unit is not None:
            d.update({"value_length": _num(self.value_length), "stderr_length": _num(self.stderr_length),
                      "length_unit": self.length_unit})
        return d


@dataclasses.dataclass(frozen=True)
class Statistics:
    """Fit statistics. ``aic``/``bic`` are -2 ln L + 2k (k ln n) of the Gaussian likelihood:
    chi-square where the error bars are known, n ln(chi2/n) per table whose error scale is
    estimated from the scatter (profiled out). ``status``: converged, at_bound (converged with a
    parameter on a bound), not_converged, no_solution."""

    chi2: float | None
    dof: int | None
    n_points: int
    n_free: int
    redchi: float | None
    aic: float | None
    bic: float | None
    converged: bool | None
    status: str
    message: str
    n_steps: int | None
    absolute_sigma: bool | None
    #: P(chi2_dof >= chi2) where the error bars are known (None where the scale is estimated)
    gof_p_value: float | None = None
    #: the goodness-of-fit verdict in words (granjax.fit._stats.goodness_of_fit)
    gof: str = ""
    #: how the parameters' ci68/ci95 are formed (normal or Student-t quantiles)
    intervals: str = ""
    #: chi2 with the errors before their estimated scale (``chi2`` is with it, equal to dof for
    #: one table; the same as ``chi2`` where the error bars are given)
    chi2_raw: float | None = None

    @property
    def max_steps_reached(self) -> bool:
        """Whether the solver stopped at options.max_steps (after its first run and the retry:
        :func:`granjax._status.steps_text`)."""
        return self.message == SOLVER_MESSAGES[STATUS_MAX_STEPS]

    def to_dict(self) -> dict:
        return jsonable(dataclasses.asdict(self))


class Record(Mapping):
    """A typed part of a result that reads like the mapping result.json writes for it (a
    read-only :class:`~collections.abc.Mapping` over :meth:`to_dict`: ``part["key"]``,
    ``part.get(key)``, ``key in part``, iteration): a frozen dataclass's fields, None-valued
    optional fields left out."""

    #: fields written only where they are not None
    _OPTIONAL: tuple = ()

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for k in self._OPTIONAL:
            if d[k] is None:
                d.pop(k)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    def __getitem__(self, key):
        return self.to_dict()[key]

    def __iter__(self):
        return iter(self.to_dict())

    def __len__(self) -> int:
        return len(self.to_dict())


@dataclasses.dataclass(frozen=True)
class SharedLambdaTest(Record):
    """The likelihood-ratio test of one lambda shared by a Couette scene's velocity and density
    (:func:`granjax.scene._shared_lambda.shared_lambda_test`; ``result.tests["shared_lambda"]``).

    ``statistic``: 2 ln(L_separate / L_shared); ``p_value`` by ``method`` (``chi2``, ``f`` or
    ``bootstrap``), with the other paths' ``p_value_chi2`` and ``p_value_f`` (F(1, ``dof_f``));
    ``scales_estimated``: the tables whose error scale was estimated; ``lam_shared``, ``lam_v``,
    ``lam_rho``: ``{"value", "stderr"}``; ``separate``: the separate fit's status, chi2, AIC;
    ``testable``: whether the density shows a free-volume profile at all; ``verdict``: in words.
    A bootstrap adds ``n_bootstrap``, ``mc_error`` (of the p-value), ``effective_dof`` (the mean
    statistic of the draws), ``bootstrap_statistic_quantiles`` and ``chi2_size`` (the chi-square
    test's actual size on these data)."""

    statistic: float
    p_value: float
    method: str
    p_value_chi2: float
    p_value_f: float | None
    dof_f: int
    scales_estimated: tuple
    fidelity: str
    lam_shared: dict
    lam_v: dict
    lam_rho: dict
    separate: dict
    parameters_at_bounds: tuple
    testable: bool
    verdict: str
    n_bootstrap: int = 0
    mc_error: float | None = None
    effective_dof: float | None = None
    bootstrap_statistic_quantiles: dict | None = None
    chi2_size: dict | None = None

    _OPTIONAL = ("mc_error", "effective_dof", "bootstrap_statistic_quantiles", "chi2_size")


@dataclasses.dataclass(frozen=True)
class Cutoff(Record):
    """An incline fit's cutoff constraints at the best fit (``result.cutoff``): how many runs
    constrain h_stop/h_start (``constraints``), the penalty's ``weight`` and ``margin``, the
    ``active`` and ``unreconciled`` runs, and (a flow table without h_stop data) the
    ``scale_bracket`` of h_stop's length that the runs allow."""

    constraints: int
    weight: float
    margin: float
    active: tuple
    unreconciled: tuple
    scale_bracket: dict | None = None

    _OPTIONAL = ("scale_bracket",)


@dataclasses.dataclass(frozen=True)
class FidelityFit(Record):
    """One fidelity's fit of a Couette scene, each at its own optimum (``result.fidelities``):
    its status, chi2, AIC, BIC, steps, parameters and observables (``{"value", "stderr"}``)."""

    fidelity: str
    status: str
    chi2: float
    aic: float
    bic: float
    n_steps: int
    parameters: dict
    observables: dict


@dataclasses.dataclass(frozen=True)
class PosteriorSummary(Record):
    """The posterior of a fit (``result.extra["posterior"]``, result.json's ``posterior``): the
    sampler in words, its settings, divergences per chain, the tempered ladder and its swap
    acceptance, why tempering was switched on (``why``), the per-parameter ``summary`` (mean,
    sd, quantiles, R-hat, ESS) and the draws' ``file``."""

    sampler: str
    num_chains: int
    num_warmup: int
    num_samples: int
    seed: int | None
    divergences: tuple
    temperatures: tuple
    cutoff_width: float | None
    swap_acceptance: list
    why: str
    summary: dict
    file: str



@dataclasses.dataclass(frozen=True)
class ErrorRule(Record):
    """How a table's error bars were made (``result.tables[name]["errors"]``, the ``rule`` of a
    fit block, :func:`granjax.scene._spec.sigmas`): the ``rule`` in words, whether the errors
    are absolute (``absolute_sigma``) or only weights whose common scale is estimated; for a
    table without an error column the rule's ``relative`` part and its ``floor`` (one value, or
    one per profile), with ``refine`` and ``floor_value`` where the fit refines the weights from
    its own model (:func:`granjax.scene._driver._refined`); ``scale_errors`` where an error
    column was scaled on request; after the fit the estimated ``scale`` (None with a
    ``scale_range`` where each profile has its own)."""

    rule: str
    absolute_sigma: bool
    relative: float | None = None
    floor: float | tuple | None = None
    scale_errors: bool | None = None
    refine: bool | None = None
    floor_value: float | None = None
    scale: float | None = None
    scale_range: tuple | None = None

    _OPTIONAL = ("relative", "floor", "scale_errors", "refine", "floor_value", "scale", "scale_range")

    def to_dict(self) -> dict:
        d = super().to_dict()
        if self.scale_range is not None:  # one scale per profile: written as null beside the range
            d["scale"] = None
        return d


@dataclasses.dataclass(frozen=True)
class TableSummary(Record):
    """A table's provenance in a result (``result.tables[name]``): its table ``kind``, the
    ``files`` read, ``n_rows``, ``n_profiles``, ``comment_lines`` skipped, the loader's
    ``notes``; for a fitted table its :class:`ErrorRule` (``errors``); for an incline flow
    table the ``stopped_runs`` (u <= 0) and how each compares to the fitted cutoff."""

    kind: str
    files: tuple
    n_rows: int
    n_profiles: int
    comment_lines: int
    notes: tuple
    errors: ErrorRule | None = None
    stopped_runs: tuple | None = None

    _OPTIONAL = ("errors", "stopped_runs")


@dataclasses.dataclass(frozen=True)
class Settings(Record):
    """The settings a result was made with (``result.options``, result.json's ``options``):
    the scene's ``units``, the fidelity asked for, used and why (None for a kind with one
    model), and the summary figure's per-run column (``plot_x``, ``[plot] x``). A kind adds
    its own settings in a subclass (:class:`granjax.scene.kinds.couette.CouetteSettings`,
    :class:`granjax.scene.kinds.incline.InclineSettings`)."""

    units: dict
    fidelity_requested: str | None = None
    fidelity: str | None = None
    fidelity_reason: str | None = None
    plot_x: str | None = None

    _OPTIONAL = ("plot_x",)


@dataclasses.dataclass(frozen=True)
class FidelityCount(Record):
    """A Couette batch's fidelity in ``result.fidelities``: how many profiles chose it by AIC,
    their summed AIC at its optimum and how many of its fits converged."""

    fidelity: str
    profiles_chosen: int
    aic_total: float
    n_converged: int


class Frame:
    """A small column table: ordered columns of equal-length 1-D arrays (numbers or strings)."""

    def __init__(self, columns: dict):
        self.columns = {str(k): np.asarray(v) for k, v in columns.items()}
        sizes = {len(v) for v in self.columns.values()}
        if len(sizes) > 1:
            raise ValueError(f"Frame columns of different lengths: {sizes}")

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def __getitem__(self, name):
        return self.columns[name]

    def __contains__(self, name) -> bool:
        return name in self.columns

    @property
    def names(self) -> list:
        return list(self.columns)

    def records(self) -> list:
        cols = [(k, v.tolist()) for k, v in self.columns.items()]
        return [jsonable({k: v[i] for k, v in cols}) for i in range(len(self))]

    def to_pandas(self):
        import pandas as pd

        return pd.DataFrame(self.columns)

    def to_csv(self, path) -> None:
        """Floats as their shortest repr (read back bit for bit), non-finite ones as empty cells."""
        with open(path, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(self.names)
            w.writerows(zip(*(_csv_cells(v) for v in self.columns.values())))

    def __repr__(self) -> str:  # pragma: no cover - display
        return f"Frame({len(self)} rows: {', '.join(self.names)})"


def _csv_cells(column) -> list:
    """One column's CSV cells, a whole column at a time (cell by cell is slow for a table of
    hundreds of profiles)."""
    cells = column.tolist()
    if getattr(column, "dtype", None) is not None and column.dtype.kind == "f":
        return [repr(x) if math.isfinite(x) else "" for x in cells]
    return [("" if not math.isfinite(x) else repr(x)) if isinstance(x, float) else x for x in cells]


@dataclasses.dataclass
class SceneResult:
    """Outcome of :func:`granjax.fit_scene` / :func:`granjax.simulate_scene`.

    ``parameters`` maps names to :class:`Estimate`; ``derived`` and ``observables`` to
    :class:`Quantity`; ``statistics`` (:class:`Statistics`, None for a batch) holds chi2, AIC,
    BIC and the status; ``options`` the settings used (fidelity chosen and why, conventions);
    ``profiles``: one row per profile of a multi-profile table; ``curves``: the data with model
    values and residuals, and the model curves with their 1-sigma bands (:class:`Frame` s,
    written as CSV); ``fidelities``: every candidate fidelity's fit; ``tests``: model tests
    (e.g. ``shared_lambda``); ``cutoff``: the flow rule's cutoff constraints. :meth:`to_dict` is
    exactly ``result.json``.
    """

    scene: str
    scene_file: str | None
    title: str | None
    operation: str
    model: str
    parameters: dict
    derived: dict
    observables: dict
    correlation: dict | None
    statistics: Statistics | None
    options: dict
    tables: dict
    notes: list
    profiles: Frame | None = None
    curves: dict = dataclasses.field(default_factory=dict)
    fidelities: list | None = None
    tests: dict = dataclasses.field(default_factory=dict)
    cutoff: dict | None = None
    extra: dict = dataclasses.field(default_factory=dict)
    versions: dict = dataclasses.field(default_factory=versions)
    #: the driver's outcome of a single-profile fit (not serialised): problem, covariance, ...
    outcome: object = dataclasses.field(default=None, repr=False, compare=False)

    # -- convenience ------------------------------------------------------------------------
    @property
    def values(self) -> dict:
        return {k: p.value for k, p in self.parameters.items()}

    @property
    def stderr(self) -> dict:
        return {k: (math.nan if p.stderr is None else p.stderr) for k, p in self.parameters.items()}

    @property
    def batch(self):
        """The per-profile table as a pandas DataFrame (None for a single profile)."""
        return None if self.profiles is None else self.profiles.to_pandas()

    @property
    def status(self) -> str:
        """converged, at_bound, not_converged, no_solution (the worst profile of a batch), or
        simulated."""
        if self.statistics is not None:
            return self.statistics.status
        return "simulated" if self.operation == "simulate" else "converged"

    @property
    def failed(self) -> bool:
        return self.status in ("not_converged", "no_solution")

    def failure(self) -> str:
        """One sentence on why the fit failed ("" if it did not)."""
        if not self.failed:
            return ""
        st = self.statistics
        if self.profiles is not None and "status" in self.profiles:
            bad = [(p, s) for p, s in zip(self.profiles["profile_id"], self.profiles["status"])
                   if s in ("not_converged", "no_solution")]
            ids = ", ".join(str(p) for p, _ in bad[:8]) + (", ..." if len(bad) > 8 else "")
            return (f"{len(bad)} of {len(self.profiles)} profile fits failed ({ids}): "
                    + "; ".join(sorted({'no model solution' if s == 'no_solution' else 'not converged'
                                        for _, s in bad})) + "; see profiles.csv")
        if st.status == "no_solution":
            return (f"the {self.options.get('fidelity') or ''} model has no solution for these data at "
                    "the best parameters found (every residual at the no-solution value)").replace("  ", " ")
        return f"the fit did not converge: {st.message} after {steps_text(st.n_steps, st.max_steps_reached)}"

    # -- serialisation ----------------------------------------------------------------------
    def curve_files(self) -> dict:
        return {name: f"{name}.csv" for name in self.curves}

    def to_dict(self) -> dict:
        d = {
            "format": FORMAT, "scene": self.scene, "scene_file": self.scene_file, "title": self.title,
            "status": self.operation, "model": self.model,
            "parameters": {k: p.to_dict() for k, p in self.parameters.items()},
            "derived": {k: q.to_dict() for k, q in self.derived.items()},
            "observables": {k: q.to_dict() for k, q in self.observables.items()},
            "correlation": self.correlation,
            "statistics": None if self.statistics is None else self.statistics.to_dict(),
            "options": self.options, "tables": self.tables,
            "batch": None if self.profiles is None else self.profiles.records(),
            "fidelities": self.fidelities, "tests": self.tests, "cutoff": self.cutoff,
            "curves": self.curve_files(), "notes": list(self.notes), **self.extra,
            "versions": self.versions,
        }
        return jsonable(d)

    def to_json(self, indent=2) -> str:
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False) + "\n"

    def validate(self) -> None:
        """Check :meth:`to_dict` against the result.json schema (raises on a mismatch)."""
        from ._schemas import validator

        errors = sorted(validator("result").iter_errors(self.to_dict()), key=lambda e: list(map(str, e.path)))
        if errors:
            raise AssertionError("result does not match the result.json schema: "
                                 + "; ".join(f"{list(e.path)}: {e.message}" for e in errors[:5]))

    def write(self, out_dir, *, figures=None) -> Path:
        """Write result.json, the CSV tables and (with ``figures``, a callable ``(result,
        folder)`` such as :func:`granjax.plot.write_scene_plots`) the figures into ``out_dir``,
        following the output contract (:mod:`granjax.scene._output`): atomically, and never over
        files granjax did not write. An ``out_dir`` that is not a path raises
        :class:`~granjax.OutputError`, a ``figures`` that is not callable
        :class:`~granjax.ParameterError`, before anything is written."""
        import os

        from .._errors import OutputError, ParameterError
        from .._text import safe

        if not isinstance(out_dir, (str, os.PathLike)) or not isinstance(os.fspath(out_dir), str):
            got = "None" if out_dir is None else f"an object of type {safe(type(out_dir).__name__, 40)}"
            raise OutputError(f"The output folder must be a path (a str or a pathlib.Path), got {got}; "
                              "nothing was written.")
        if figures is not None and not callable(figures):
            got = f"an object of type {safe(type(figures).__name__, 40)}"
            raise ParameterError("write: figures must be None or a function (result, folder), such as "
                                 f"granjax.plot.write_scene_plots, got {got}; nothing was written.")

        def fill(tmp: Path):
            (tmp / "result.json").write_text(self.to_json(), encoding="utf-8")
            for name, frame in self.curves.items():
                frame.to_csv(tmp / f"{name}.csv")
            if self.profiles is not None:
                self.profiles.to_csv(tmp / "profiles.csv")
            if figures is not None:
                figures(self, tmp)

        return write_output_dir(out_dir, fill)

    # -- the report a physicist reads -------------------------------------------------------
    def report(self) -> str:
        from ._report import report

        return report(self)

    def __repr__(self) -> str:  # pragma: no cover - display
        return self.report()

    def _repr_html_(self) -> str:  # pragma: no cover - display
        import html

        return f"<pre>{html.escape(self.report())}</pre>"
