"""The scene-kind contract: what a kind of experiment declares, and the registry of kinds.

A scene kind (``scene = "couette"`` in a scene file) is one :class:`SceneKind`: it declares its
tables (:class:`TableSpec`: the row schema, the value and error columns, the sort keys, the
default error rule), its scene-level keys and ``[options]`` (JSON Schema fragments), checks its
units and tables, builds a plan from a checked scene, fits it into a
:class:`~granjax.scene.SceneResult`, ranks candidate models (:class:`Candidate`) and names its
figures. Everything else (reading the tables, the scene schema, the output folder, the CLI, the
report) is shared and never branches on the kind: :mod:`granjax.scene._api` asks the registry.

The built-in kinds live in :mod:`granjax.scene.kinds` (``couette``, ``incline``); a package of
its own registers more with :func:`register_kind` (or through the entry-point group
``granjax.scene_kinds``, loaded the first time an unknown kind is asked for).

No JAX here: ``granjax validate`` reads the declarations.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Mapping

from .._errors import DataError

__all__ = ["Candidate", "SceneKind", "TableSpec", "kinds", "known", "register_kind", "scene_kind", "table_spec",
           "unregister_kind"]

#: entry-point group of plugin kinds (``name = "package.module:KIND"``, a SceneKind instance)
ENTRY_POINTS = "granjax.scene_kinds"


@dataclasses.dataclass(frozen=True)
class TableSpec:
    """One table a kind reads (``[data.<name>]`` of a scene file).

    ``kind``: the name of its row schema (a table kind, unique over all scene kinds);
    ``row_schema``: that JSON Schema (draft 2020-12, one row; None: the package's
    ``granjax/schemas/<kind>.json``), with the table rules ``x-one-of-columns``, ``x-unique``
    and ``x-min-rows``; ``value`` and ``error``: the measured column and its optional one-sigma
    column; ``sort``: the columns after ``profile_id`` that put the rows in canonical order;
    ``rule``: ``(relative, floor)`` of the default error rule where the table has no error
    column (``floor``: a number, ``"auto"`` or ``"scatter"``; :func:`granjax.scene._spec.sigmas`);
    ``unique_by``: the columns that must not repeat together within a profile (default: each
    ``x-unique`` column alone)."""

    kind: str
    value: str
    error: str
    sort: tuple = ()
    rule: tuple = (0.05, 0.0)
    row_schema: Mapping | None = None
    unique_by: tuple = ()


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One row of ``compare_scene``: a candidate model fitted to one data set (the ``data``
    column groups the rows that are ranked together). ``aic``/``bic``: -2 ln L + 2k (k ln n)."""

    data: str
    model: str
    formula: str
    k: int
    n: int
    chi2: float | None
    aic: float | None
    bic: float | None
    status: str
    converged: bool
    parameters: str = ""

    @classmethod
    def of(cls, row) -> "Candidate":
        """A Candidate from itself or from a mapping of its fields."""
        return row if isinstance(row, cls) else cls(**{f.name: row[f.name] for f in dataclasses.fields(cls)
                                                        if f.name in row})


class SceneKind:
    """Base class of a scene kind. Subclass it, set the class attributes, implement
    :meth:`fit` (and :meth:`compare`, :meth:`simulate`, :meth:`figures` where the kind has
    them), and :func:`register_kind` an instance.

    Class attributes: ``name`` (the scene file's ``scene = "..."``), ``description`` (one
    line), ``tables`` (table name -> :class:`TableSpec`), ``keys`` and ``options`` (scene-level
    keys and ``[options]`` keys -> JSON Schema fragments; a built-in kind's are in the package's
    scene schema already), ``fidelities`` (values of ``fit_scene(fidelity=...)``; empty: the
    kind has one model).
    """

    name: str = ""
    description: str = ""
    tables: Mapping = {}
    keys: Mapping = {}
    options: Mapping = {}
    fidelities: tuple = ()

    # -- loading (no JAX) -----------------------------------------------------------------------
    def check_units(self, units: dict, tables, probs) -> dict:
        """The scene's ``[units]`` completed with the kind's defaults (``length``: ``"d"``,
        ``velocity``: ``"arbitrary"``); problems go to ``probs`` (:class:`~granjax.scene._load.Problems`)."""
        units.setdefault("length", "d")
        units.setdefault("velocity", "arbitrary")
        return units

    def prepare_table(self, table, units, probs):
        """A table in the kind's canonical columns before its rows are sorted (e.g. distances
        turned into layers); return it (or a changed copy), or None after adding a problem."""
        return table

    def check_table(self, table, units, probs) -> None:
        """Checks of a sorted, de-duplicated table that need the kind's physics (data that its
        model cannot describe, implausible geometry): problems to ``probs``, notes to ``table.notes``."""

    def check_tables(self, tables: Mapping, units, probs) -> None:
        """Checks across the scene's checked tables (``tables``: name -> table; incline: the
        flowing thicknesses against h_stop): problems to ``probs``, notes to a table's ``notes``."""

    # -- fitting --------------------------------------------------------------------------------
    def plan(self, scene, fidelity=None):
        """A checked plan of the scene (``validate`` runs it: every input error before a fit)."""
        return None

    def check_posterior(self, scene, plan) -> None:
        """Raise :class:`~granjax.DataError` where a posterior cannot be sampled for this plan."""

    def fit(self, scene, plan, *, options, progress):
        """Fit the plan; returns a :class:`~granjax.scene.SceneResult` (``options``: the
        :class:`~granjax.scene._driver.FitOptions`; ``progress``: a factory of progress
        reporters or None)."""
        raise NotImplementedError(f"the {self.name} scene kind cannot fit")

    def simulate(self, scene, plan, fidelity=None):
        """Model curves at the scene's parameter values (a SceneResult that says ``simulated``)."""
        raise DataError(f"granjax simulate: the {self.name} scene kind has no simulation")

    def compare(self, scene, plan, *, options) -> list:
        """Candidate models of the scene's data (:class:`Candidate` rows)."""
        raise DataError(f"granjax compare: the {self.name} scene kind has no candidate models")

    def figures(self, result, curves: dict) -> list:
        """The :class:`~granjax.plot.FigureData` of the kind's own figures of ``result``."""
        return []

    def __repr__(self) -> str:
        return f"<scene kind {self.name!r}: {', '.join(self.tables)}>"


_KINDS: dict = {}
_LOCK = threading.RLock()
#: ``version`` counts the registrations: the scene schema built from the registry is cached per version
_STATE = {"builtin": False, "entry_points": False, "version": 0}


def _check(kind) -> None:
    if not isinstance(kind, SceneKind):
        raise TypeError(f"register_kind: a SceneKind instance is needed, got {type(kind).__name__}")
    if not (isinstance(kind.name, str) and kind.name.isidentifier()):
        raise ValueError(f"register_kind: the kind's name must be an identifier, got {kind.name!r}")
    if not kind.tables or not all(isinstance(t, TableSpec) for t in kind.tables.values()):
        raise ValueError(f"register_kind: kind {kind.name!r} declares no tables, or a table that is "
                         "not a TableSpec")
    mine = {t.kind for t in kind.tables.values()}
    for other in _KINDS.values():
        if other.name != kind.name and mine & {t.kind for t in other.tables.values()}:
            raise ValueError(f"register_kind: table kind(s) {sorted(mine & {t.kind for t in other.tables.values()})} "
                             f"of {kind.name!r} are already those of {other.name!r}")
    for spec in kind.tables.values():
        if spec.row_schema is None and kind.name not in _BUILTIN:
            raise ValueError(f"register_kind: table kind {spec.kind!r} of {kind.name!r} needs its row_schema")


_BUILTIN = ("couette", "incline")


def _builtin() -> None:
    if _STATE["builtin"]:
        return
    with _LOCK:
        if not _STATE["builtin"]:
            from .kinds import couette, incline

            for k in (couette.KIND, incline.KIND):
                _KINDS.setdefault(k.name, k)
            _STATE["builtin"] = True


def register_kind(kind: SceneKind, *, replace: bool = False) -> SceneKind:
    """Register a scene kind (returns it). A name already taken raises ValueError unless
    ``replace``; so does a table kind another scene kind declares."""
    _builtin()
    _check(kind)
    with _LOCK:
        if kind.name in _KINDS and not replace and _KINDS[kind.name] is not kind:
            raise ValueError(f"register_kind: a scene kind {kind.name!r} is registered already")
        _KINDS[kind.name] = kind
        _FAILED.pop(kind.name, None)
        _STATE["version"] += 1
    return kind


def unregister_kind(name: str) -> None:
    """Remove a registered plugin kind (the built-in kinds stay)."""
    if name in _BUILTIN:
        raise ValueError(f"unregister_kind: {name!r} is a built-in scene kind")
    with _LOCK:
        _KINDS.pop(name, None)
        _FAILED.pop(name, None)
        _STATE["version"] += 1


def _entry_points() -> None:
    """Load the plugin kinds of the entry-point group, once (under the registry's lock: a second
    thread waits for them instead of seeing a half-loaded registry)."""
    if _STATE["entry_points"]:
        return
    from importlib import metadata

    with _LOCK:
        if _STATE["entry_points"]:
            return
        for ep in metadata.entry_points(group=ENTRY_POINTS):
            if ep.name not in _KINDS:
                try:
                    register_kind(ep.load())
                except Exception as exc:  # a broken plugin: said where a scene names it (known)
                    _FAILED[ep.name] = f"{ep.value}: {type(exc).__name__}: {exc}"
        _STATE["entry_points"] = True


def version() -> int:
    """How many times the registry changed (the key of the schemas built from it)."""
    _builtin()
    return _STATE["version"]


#: plugin kinds of the entry-point group that failed to load: name -> why
_FAILED: dict = {}


def known(name: str) -> bool:
    """Whether a scene kind ``name`` is registered, the plugins of the entry-point group loaded
    once where it is not yet."""
    _builtin()
    if name not in _KINDS:
        _entry_points()
        if name in _FAILED:
            from .._text import safe

            raise DataError(f"The scene kind {safe(name)!r} is a plugin (entry point {ENTRY_POINTS!r}) that "
                            f"failed to load: {safe(_FAILED[name], 300)}.")
    return name in _KINDS


def kinds() -> dict:
    """Name -> :class:`SceneKind` of every registered kind (the built-in ones first)."""
    _builtin()
    return dict(_KINDS)


def scene_kind(name: str) -> SceneKind:
    """The registered kind ``name`` (plugins of the entry-point group loaded once, on a miss);
    KeyError if there is none."""
    known(name)
    return _KINDS[name]


def table_spec(table_kind: str) -> TableSpec:
    """The :class:`TableSpec` of a table kind (a row-schema name), whichever scene kind has it."""
    for k in kinds().values():
        for spec in k.tables.values():
            if spec.kind == table_kind:
                return spec
    raise KeyError(f"no table kind {table_kind!r}")
