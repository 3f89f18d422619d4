"""Reading a scene (TOML file or dict) and its tables into checked, canonical form.

Everything a user can get wrong is collected as a *problem* (file, row, column, message) and
reported together as one :class:`~granjax.DataError` whose message is a single paragraph. Rows
are counted from 1 after the header line (row 1 is line 2 of a CSV file without comments).

Canonical form: column aliases applied, constants added, distances turned into layers, rows
filtered, numbers checked, and the rows of every table **sorted into a canonical order**
(profile, then the table's own key columns, then every other column), so that the order of
the rows in a file never changes a result: every per-row quantity computed later (error bars,
automatic noise floors, masks) is computed on the canonical rows.

No JAX and no pandas here: ``granjax validate`` runs this module alone.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import fnmatch
import math
import os
import re
import tomllib
from pathlib import Path

import numpy as np

from .._errors import DataError
from .._text import safe
from ._kind import kinds, known, scene_kind, table_spec
from ._schemas import row_schema, validator
from ._tables import LIMITS, RawTable, check_readable_file, from_frame, read_table, to_float

__all__ = ["Problems", "Scene", "Table", "load_scene", "table_columns"]

LENGTH_UNITS_M = {"um": 1e-6, "mm": 1e-3, "cm": 1e-2, "m": 1.0}
VELOCITY_UNITS_MS = {"mm/s": 1e-3, "cm/s": 1e-2, "m/s": 1.0}
_MAX_LISTED = 12

def kind_keys() -> dict:
    """Scene kind -> the scene-level keys that belong to it only (``fidelity``, ``xi_family``, ...)."""
    return {name: tuple(k.keys) for name, k in kinds().items()}


def kind_options() -> dict:
    """Scene kind -> the ``[options]`` keys that belong to it only."""
    return {name: tuple(k.options) for name, k in kinds().items()}


#: the [data.<table>] keys that only some table kinds take (the loader refuses them elsewhere;
#: ``granjax init`` shows them only there)
TABLE_KEY_KINDS = {"velocity": ("incline_flow",), "slip": ("incline_flow",)}


def table_columns(kind: str) -> tuple[str, ...]:
    """Canonical columns of a table kind (its row schema's properties, without profile_id)."""
    return tuple(k for k in row_schema(kind)["properties"] if k != "profile_id")


class Problems:
    """Collects input problems; :meth:`raise_if_any` raises one DataError listing them all."""

    def __init__(self, context: str):
        self.context = context
        self.items: list[str] = []

    def add(self, message: str, *, file=None, row: int | None = None, column: str | None = None,
            canonical: str | None = None) -> None:
        """``column``: the file's own name of the column; ``canonical``: granjax's name of it,
        added in parentheses where the two differ (``column 'h_mm' (read as 'h')``)."""
        where = []
        if file is not None:
            where.append(safe(file, 160))
        if row is not None:
            where.append(f"row {row}")
        if column is not None:
            where.append(f"column {safe(column)!r}" + (f" (read as {safe(canonical)!r})"
                                                        if canonical is not None and canonical != column else ""))
        self.items.append((", ".join(where) + ": " if where else "") + message)

    def __bool__(self) -> bool:
        return bool(self.items)

    def raise_if_any(self) -> None:
        if not self.items:
            return
        shown = self.items[:_MAX_LISTED]
        more = len(self.items) - len(shown)
        text = "; ".join(shown) + (f"; and {more} more problem(s)" if more > 0 else "")
        n = len(self.items)
        raise DataError(
            f"Invalid input in {self.context} ({n} problem{'s' if n > 1 else ''}; rows are counted "
            f"from 1 after the header): {text}."
        )


def did_you_mean(name: str, known) -> str:
    close = difflib.get_close_matches(str(name), list(known), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def named(sources: dict, column: str) -> dict:
    """``column=`` and ``canonical=`` of :meth:`Problems.add` for granjax's column ``column``:
    the file's own name of it (``sources``: canonical -> the file's name, where they differ)."""
    return {"column": sources.get(column, column), "canonical": column}


def natural_key(text: str):
    """Sort key that orders ``p2`` before ``p10`` and numbers numerically."""
    return tuple((0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", str(text)) if t)


@dataclasses.dataclass(frozen=True)
class Extent:
    """A table's size before its ``keep`` filter dropped rows: the programs that fit it are
    padded to the size buckets of this extent, not of the rows kept, so a scene whose filter
    changes (or a table filtered to fewer rows) reuses the compiled programs of the whole table
    (README, "Start-up, caching and speed")."""

    #: the table's rows before the filter
    rows: int
    #: the most rows of one profile, before the filter
    profile_rows: int
    #: the deepest layer of the table's positions, before the filter (None: no positions)
    n_max: float | None = None


@dataclasses.dataclass
class Table:
    """One checked data table in canonical column names and canonical row order.

    ``columns`` maps canonical names to float arrays; ``profile_id`` holds the profile of every
    row (``"all"`` for a table of one profile); ``file_index``/``row`` say where each row came
    from (``files[file_index]``, row counted from 1 after the header).
    """

    name: str
    kind: str
    columns: dict
    profile_id: np.ndarray
    files: list
    file_index: np.ndarray
    row: np.ndarray
    notes: list = dataclasses.field(default_factory=list)
    error_model: dict = dataclasses.field(default_factory=dict)
    has_ids: bool = False
    #: comment lines (starting with '#', before the header) in the table's files
    comment_lines: int = 0
    #: incline flow tables: what ``u`` measures, ``"mean"`` (depth average) or ``"surface"``
    velocity: str = "mean"
    #: incline flow tables of surface velocities: the basal slip over the surface velocity
    #: (None: not given; then the profiles' fitted slip where the scene fits one, else 0)
    slip: float | None = None
    #: whether ``slip`` is the scene's profiles' fitted slip fraction (not the user's number)
    slip_fitted: bool = False
    #: the file's own columns, under the user's names and as read (strings or numbers), for the
    #: canonical rows: passed through to the output tables (:func:`granjax.scene._build.with_user_columns`)
    user: dict = dataclasses.field(default_factory=dict)
    #: the table's size before its ``keep`` filter, where the filter dropped rows (else None)
    extent: Extent | None = None
    #: canonical column -> the file's own name of the column it was read from, where the two
    #: differ (an alias, the column of a ``y`` transform, layers computed from distances): the
    #: name the messages give
    sources: dict = dataclasses.field(default_factory=dict)
    #: the ``data.<name>.y`` transform that computed the positions y (None: read as they are)
    y_from: dict | None = None

    @property
    def n_rows(self) -> int:
        return int(len(self.row))

    @functools.cached_property
    def ids(self) -> list:
        return sorted(set(self.profile_id.tolist()), key=natural_key)

    @property
    def n_profiles(self) -> int:
        return len(self.ids)

    @property
    def multi(self) -> bool:
        return self.n_profiles > 1

    def __getitem__(self, column: str) -> np.ndarray:
        return self.columns[column]

    def __contains__(self, column: str) -> bool:
        return column in self.columns

    def named(self, column: str) -> dict:
        """``column=`` and ``canonical=`` of :meth:`Problems.add`: the file's name of ``column``."""
        return named(self.sources, column)

    def where(self, i: int) -> tuple[str, int]:
        """``(file, row)`` of canonical row ``i``."""
        return self.files[int(self.file_index[i])], int(self.row[i])

    def subset(self, mask) -> "Table":
        mask = np.asarray(mask)
        return dataclasses.replace(self, columns={k: v[mask] for k, v in self.columns.items()},
                                   profile_id=self.profile_id[mask], file_index=self.file_index[mask],
                                   row=self.row[mask], user={k: v[mask] for k, v in self.user.items()})

    @functools.cached_property
    def groups(self) -> dict:
        """Profile id -> indices of its rows (ascending): one sort, O(N log N), so that a table
        of thousands of profiles is split in one pass, not one scan of the rows per profile."""
        if len(self.profile_id) == 0:
            return {}
        keys, inverse = np.unique(self.profile_id.astype(str), return_inverse=True)
        order = np.argsort(inverse, kind="stable")
        bounds = np.concatenate([[0], np.cumsum(np.bincount(inverse, minlength=len(keys)))])
        first = {k: self.profile_id[order[a]] for k, a in zip(keys, bounds[:-1])}
        return {first[k]: order[a:b] for k, a, b in zip(keys, bounds[:-1], bounds[1:])}

    def profile(self, pid) -> "Table":
        return self.subset(self.groups.get(pid, np.zeros(0, dtype=int)))

    def to_pandas(self):
        """The canonical rows as a pandas DataFrame (with ``profile_id``, ``_file``, ``_row``)."""
        import pandas as pd

        return pd.DataFrame({**self.columns, "profile_id": self.profile_id,
                             "_file": [self.files[i] for i in self.file_index], "_row": self.row})


@dataclasses.dataclass(frozen=True)
class Scene:
    kind: str
    path: Path | None
    base_dir: Path
    raw: dict
    tables: dict
    units: dict
    options: dict
    parameters: dict
    title: str | None = None

    @property
    def label(self) -> str:
        return safe(self.path, 200) if self.path is not None else "<scene dict>"

    @property
    def notes(self) -> list:
        """The tables' notes (unusual but possible input: a profile 600 layers deep, angles
        beyond 60 degrees), made while loading: ``granjax validate`` prints them, a result
        carries them."""
        return [n for t in self.tables.values() for n in t.notes]

    def setting(self, key, default=None):
        """A scene-level key (``fidelity``, ``xi_family``, ...) or its default."""
        return self.raw.get(key, default)


# --------------------------------------------------------------------------------------------
# scene file


def _read_toml(path: Path) -> dict:
    probs = Problems(f"scene {safe(path, 200)}")
    if check_readable_file(path, probs, what="scene file", max_bytes=LIMITS.scene_bytes) is None:
        msg = probs.items[0]
        raise DataError(f"Scene file {msg}.")
    try:
        with open(path, "rb") as f:
            raw = f.read()
        text = raw.decode("utf-8")
        why = _toml_shape(text)
        if why:
            raise DataError(f"Scene file {safe(path, 200)}: {why}.")
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"Scene file {safe(path, 200)} is not valid TOML: {safe(exc, 200)}.") from None
    except UnicodeDecodeError:
        raise DataError(f"Scene file {safe(path, 200)} is not UTF-8 text.") from None
    except OSError as exc:
        raise DataError(f"Scene file {safe(path, 200)} cannot be read: {safe(exc.strerror)}.") from None


_KEY_BREAKS = frozenset(" \t\r\n=,[]{}")


def _toml_shape(text: str) -> str | None:
    """Why the TOML parser must not see ``text`` (None: it may), found in one linear pass
    before parsing: nesting of tables, arrays and inline tables deeper than
    ``LIMITS.toml_depth`` (Python's parser recurses: RecursionError), a dotted key of more
    parts than that, or a bare key or value longer than ``LIMITS.toml_token`` characters
    (the parser's work grows with the square of a dotted key's length). Quoted strings and
    comments are skipped."""
    depth = dots = run = 0
    i, n = 0, len(text)
    line = 1
    while i < n:
        c = text[i]
        if c in "\"'":
            quote = text[i:i + 3] if text[i:i + 3] in ('"""', "'''") else c
            j = i + len(quote)
            while j < n and not text.startswith(quote, j):
                if text[j] == "\n":
                    line += 1
                    if len(quote) == 1:
                        break  # an unterminated string: the parser reports it
                j += 2 if (text[j] == "\\" and quote[0] == '"') else 1
            i = j + len(quote)
            continue
        if c == "#":
            j = text.find("\n", i)
            i = n if j < 0 else j
            continue
        if c == "\n":
            line += 1
        if c in "[{":
            depth += 1
            if depth > LIMITS.toml_depth:
                return f"line {line}: tables or arrays nested more than {LIMITS.toml_depth} deep"
        elif c in "]}":
            depth -= 1
        if c in _KEY_BREAKS:
            dots = run = 0
        else:
            run += 1
            dots += c == "."
            if dots >= LIMITS.toml_depth:
                return f"line {line}: a dotted key of more than {LIMITS.toml_depth} parts"
            if run > LIMITS.toml_token:
                return f"line {line}: a key or value longer than {LIMITS.toml_token} characters"
        i += 1
    return None


#: keys whose value may be infinite (a bound that is no bound); every other number of a scene
#: must be finite, and none may be NaN
_INFINITE_OK = frozenset({"min", "max"})


def _number_problems(raw, probs, where=()) -> None:
    """Every number in the scene finite (NaN nowhere; +-inf only for bounds), named by its key."""
    if isinstance(raw, dict):
        for k, v in raw.items():
            _number_problems(v, probs, (*where, str(k)))
    elif isinstance(raw, (list, tuple)):
        for k, v in enumerate(raw):
            _number_problems(v, probs, (*where, str(k)))
    elif isinstance(raw, (float, np.floating)) and not math.isfinite(raw):
        key = ".".join(safe(w) for w in where) or "(top level)"
        if math.isnan(raw):
            probs.add(f"key {key}: NaN is not a value granjax can use; give a number")
        elif not where or where[-1] not in _INFINITE_OK:
            probs.add(f"key {key}: {raw} is not a value granjax can use; give a finite number")


def _schema_problems(raw: dict, label: str) -> Problems:
    probs = Problems(f"scene {label}")
    for err in sorted(validator("scene").iter_errors(raw), key=lambda e: list(map(str, e.path))):
        key = ".".join(safe(p) for p in err.absolute_path) or "(top level)"
        msg = safe(err.message, 300)
        if err.validator == "enum":
            allowed = ", ".join(repr(x) for x in err.validator_value)
            msg = f"{safe(err.instance)!r} is not allowed (allowed: {allowed})"
            if key.startswith("units."):
                msg = f"unknown unit {safe(err.instance)!r} (known: {allowed})"
        elif err.validator == "additionalProperties":
            known = list(err.schema.get("properties", {}))
            extra = [k for k in err.instance if k not in known]
            # a key of another section (bead_diameter at the top level): name that section
            from ._keys import misplaced  # here: _keys may run as __main__ (python -m, --write)

            moved = {k: misplaced(k, err.instance[k], err.absolute_path) for k in extra}
            for k in extra:
                if moved[k]:
                    probs.add(moved[k])
            extra = [k for k in extra if not moved[k]]
            if not extra:
                continue
            hints = [f"{safe(k)!r}{did_you_mean(k, known)}" for k in extra]
            msg = f"unknown key(s) {', '.join(hints)}; known keys: {', '.join(known)}"
        elif err.validator == "oneOf" and key.startswith("parameters."):
            # a key of another section inside a parameter's table (bead_diameter in
            # [parameters.lam_star]): name that section; the rest is checked as a parameter
            from ._keys import misplaced

            inst = err.instance if isinstance(err.instance, dict) else {}
            branch = next((b for b in err.validator_value if "properties" in b), {})
            moved = [m for m in (misplaced(k, v, err.absolute_path) for k, v in inst.items()
                                 if k not in branch.get("properties", {})) if m]
            for m in moved:
                probs.add(m)
            rest = {k: v for k, v in inst.items() if k in branch.get("properties", {})}
            if moved and validator("scene").evolve(schema=err.schema).is_valid(rest):
                continue
            msg = ("a parameter is a number or a table { value = ..., min = ..., max = ..., "
                   f"vary = true|false }}, got {safe(err.instance)!r}")
        elif err.validator == "type":
            msg = f"{safe(err.instance)!r} is not of type {err.validator_value!r}"
        probs.add(f"key {key}: {msg}")
    return probs


def load_scene(scene, data: dict | None = None, *, base_dir=None) -> Scene:
    """Read and check a scene: a path to a TOML file, or the same content as a dict.

    ``data`` maps table names (``"velocity"``, ``"flow"``, ...) to pandas DataFrames, dicts of
    columns or paths that replace, or supply, the tables' ``path``. Relative paths are resolved
    against the scene file's folder (``base_dir``, or the current directory, for a dict).
    """
    if isinstance(scene, Scene):
        return scene
    if isinstance(scene, (str, os.PathLike)):
        path = Path(scene)
        raw = _read_toml(path)
        base = Path(base_dir) if base_dir is not None else path.parent
    elif isinstance(scene, dict):
        path = None
        raw = dict(scene)
        base = Path(base_dir) if base_dir is not None else Path.cwd()
    else:
        raise DataError(f"A scene is a path to a TOML file or a dict, got {safe(type(scene).__name__)}.")
    label = safe(path, 200) if path is not None else "<scene dict>"
    if data is not None and not isinstance(data, dict):
        raise DataError(f"data must be a dict of table name -> DataFrame, dict of columns or path, "
                        f"got {safe(type(data).__name__)}.")
    data = dict(data or {})
    raw_data = dict(raw.get("data", {}) or {}) if isinstance(raw.get("data", {}), dict) else raw.get("data")
    if isinstance(raw_data, dict):
        for name in data:
            raw_data.setdefault(name, {})
        raw = {**raw, "data": raw_data}
    if isinstance(raw.get("scene"), str):
        known(raw["scene"])  # a plugin kind of the entry-point group, loaded before the schema asks
    probs = _schema_problems(raw, label)
    _number_problems(raw, probs)
    probs.raise_if_any()

    kind = raw["scene"]
    probs = Problems(f"scene {label}")
    allowed = {t: spec.kind for t, spec in scene_kind(kind).tables.items()}
    for name in raw["data"]:
        if name not in allowed:
            probs.add(f"key data.{safe(name)}: a {kind} scene has no table {safe(name)!r}"
                      f"{did_you_mean(name, allowed)} (its tables: {', '.join(allowed)})")
    for other, keys in kind_keys().items():
        if other != kind:
            for key in keys:
                if key in raw:
                    probs.add(f"key {key}: is an option of {other} scenes, not used by a {kind} scene")
    for other, keys in kind_options().items():
        if other != kind:
            for key in keys:
                if key in raw.get("options", {}):
                    probs.add(f"key options.{key}: is an option of {other} scenes, not used by a "
                              f"{kind} scene")
    for name in data:
        if name not in raw["data"]:
            probs.add(f"data[{safe(name)!r}]: no such table in the scene")
    probs.raise_if_any()

    units = scene_kind(kind).check_units(dict(raw.get("units", {})), raw["data"], probs)
    options = dict(raw.get("options", {}))
    wall = options.get("wall_at")
    if wall is not None and wall > LIMITS.layer:
        probs.add(f"key options.wall_at: {wall} is beyond the largest layer index read "
                  f"({LIMITS.layer})")
    probs.raise_if_any()

    tables: dict[str, Table] = {}
    for name, spec in raw["data"].items():
        t = _load_table(name, allowed[name], spec, data.get(name), base, units, kind, probs)
        if t is not None:
            tables[name] = t
    probs.raise_if_any()
    scene_kind(kind).check_tables(tables, units, probs)
    probs.raise_if_any()
    x = raw.get("plot", {}).get("x")
    if x is not None:
        _plot_x(x, tables, probs)
        probs.raise_if_any()
    return Scene(kind=kind, path=path, base_dir=base, raw=raw, tables=tables, units=units,
                 options=options, parameters=dict(raw.get("parameters", {})),
                 title=raw.get("title"))


# --------------------------------------------------------------------------------------------
# tables


def _resolve_paths(spec_path, base: Path, name: str, probs) -> list[Path]:
    items = [spec_path] if isinstance(spec_path, str) else list(spec_path)
    out: list[Path] = []
    for item in items:
        p = Path(item)
        p = p if p.is_absolute() else base / p
        if any(ch in item for ch in "*?["):
            hits = _bounded_glob(p, name, probs)
            if hits is None:
                return []
            hits = sorted(hits, key=lambda q: natural_key(q.name))
            if not hits:
                probs.add(f"key data.{name}.path: the pattern matches no file", file=p)
            out.extend(hits)
        else:
            out.append(p)
        if len(out) > LIMITS.files:
            probs.add(f"key data.{name}.path names more than {LIMITS.files} files")
            return []
    seen: dict = {}
    for p in out:
        key = os.path.realpath(p)
        if key in seen:
            probs.add(f"key data.{name}.path names the file {safe(p, 160)} more than once"
                      + (f" (also as {safe(seen[key], 160)})" if str(seen[key]) != str(p) else ""))
            return []
        seen[key] = p
    return out


#: folders a table's glob pattern never walks: the kernel's and the devices' pseudo-files
_NO_WALK = ("/proc", "/sys", "/dev")


def _bounded_glob(pattern: Path, name: str, probs) -> list[Path] | None:
    """The files ``pattern`` matches (``glob`` rules: ``*``, ``?``, ``[...]`` within one path
    component, hidden names only where the component starts with a dot), walked level by level
    with a budget (``LIMITS.glob_dirs`` folders, ``LIMITS.glob_entries`` entries,
    ``LIMITS.files`` matches) and never into /proc, /sys or /dev; None with a problem recorded
    where the budget runs out."""
    parts = pattern.parts
    level = [Path(parts[0])]
    dirs = entries = 0
    for k, part in enumerate(parts[1:], 1):
        last = k == len(parts) - 1
        nxt = []
        if not any(ch in part for ch in "*?["):
            nxt = [d / part for d in level if (d / part).exists() and (last or (d / part).is_dir())]
        else:
            for d in level:
                real = os.path.realpath(d)
                if any(real == r or real.startswith(r + os.sep) for r in _NO_WALK):
                    probs.add(f"key data.{name}.path: the pattern reaches {safe(real)}, whose "
                              "pseudo-files granjax does not read", file=pattern)
                    return None
                dirs += 1
                if dirs > LIMITS.glob_dirs:
                    probs.add(f"key data.{name}.path: the pattern walks more than "
                              f"{LIMITS.glob_dirs} folders; make it narrower", file=pattern)
                    return None
                try:
                    with os.scandir(d) as it:
                        for e in it:
                            entries += 1
                            if entries > LIMITS.glob_entries:
                                probs.add(f"key data.{name}.path: the pattern looks at more than "
                                          f"{LIMITS.glob_entries} folder entries; make it narrower",
                                          file=pattern)
                                return None
                            if e.name.startswith(".") and not part.startswith("."):
                                continue
                            if fnmatch.fnmatchcase(e.name, part):
                                try:
                                    if last or e.is_dir():
                                        nxt.append(d / e.name)
                                except OSError:
                                    continue
                except OSError:
                    continue
        if len(nxt) > LIMITS.files:
            probs.add(f"key data.{name}.path names more than {LIMITS.files} files", file=pattern)
            return None
        level = nxt
    return level


def _canonical_id(x) -> str:
    if isinstance(x, (float, np.floating)) and math.isfinite(x) and float(x).is_integer():
        return str(int(x))
    return str(x).strip()


def _apply_aliases(raw: RawTable, name, kind, columns, probs) -> dict | None:
    """``{canonical name: array}`` of the file's columns after ``columns = {canon = "file"}``."""
    known = table_columns(kind) + ("profile_id",)
    cols = dict(raw.columns)
    ok = True
    for canon, src in columns.items():
        if canon not in known:
            probs.add(f"key data.{name}.columns: {safe(canon)!r} is not a column of a {name} table"
                      f"{did_you_mean(canon, known)} (its columns: {', '.join(known)}); an alias "
                      "reads canonical = \"name in the file\"", file=raw.label)
            ok = False
            continue
        if src not in cols:
            probs.add(f"column {safe(src)!r} named in data.{name}.columns (for {canon!r}) is not in "
                      f"the file{did_you_mean(src, raw.names)} (columns found: "
                      f"{', '.join(safe(c) for c in raw.names)})", file=raw.label)
            ok = False
            continue
        if canon in cols and canon != src:
            probs.add(f"data.{name}.columns maps {safe(src)!r} to {canon!r}, but the file has a "
                      f"column {canon!r} too; rename one of them", file=raw.label)
            ok = False
            continue
        cols[canon] = cols.pop(src)
    return cols if ok else None


def _missing_required(kind, cols, name, label, probs) -> bool:
    rules = row_schema(kind)
    missing = [c for c in rules.get("required", []) if c not in cols]
    either = rules.get("x-one-of-columns")
    if either and not any(c in cols for c in either):
        missing.append(" or ".join(either))
    if not missing:
        return False
    found = [c for c in cols]
    hints = []
    for c in missing:
        first = c.split(" or ")[0]
        close = difflib.get_close_matches(first, found, n=1, cutoff=0.4) or [
            f for f in found if f.lower().startswith(first.lower())][:1]
        hints.append(f"{c!r}" + (f" (is {safe(close[0])!r} it? map it with data.{name}.columns = "
                                 f"{{ {first} = \"{safe(close[0])}\" }})" if close else ""))
    probs.add(f"missing required column(s) {', '.join(hints)}; columns found: "
              f"{', '.join(safe(c) for c in found) or '(none)'}", file=label)
    return True


def _check_values(kind, label, values, keep_mask, rows, sources, probs) -> None:
    """Range rules of the row schema, vectorised (minimum, exclusive bounds, integers)."""
    props = row_schema(kind)["properties"]
    for col, v in values.items():
        rule = props.get(col, {})
        bad = np.zeros(len(v), bool)
        what = []
        for key, test, text in (("minimum", lambda x, b: x < b, "must be >= {}"),
                                ("exclusiveMinimum", lambda x, b: x <= b, "must be > {}"),
                                ("maximum", lambda x, b: x > b, "must be <= {}"),
                                ("exclusiveMaximum", lambda x, b: x >= b, "must be < {}")):
            if key in rule:
                hit = test(v, rule[key]) & keep_mask
                if hit.any():
                    for i in np.flatnonzero(hit)[:5]:
                        msg = (f"error bar {v[i]:g} must be > 0" if col.endswith("_err")
                               else f"value {v[i]:g} {text.format(rule[key])}")
                        probs.add(msg, file=label, row=int(rows[i]), **named(sources, col))
                    bad |= hit
                    what.append(key)
        if rule.get("multipleOf") == 1:
            hit = (v != np.round(v)) & keep_mask
            for i in np.flatnonzero(hit)[:5]:
                probs.add(f"layer index {v[i]:g} is not an integer", file=label, row=int(rows[i]),
                          **named(sources, col))
            bad |= hit
        if bad.sum() > 5:
            probs.add(f"{int(bad.sum())} rows in all break the rules of column {safe(sources.get(col, col))!r}",
                      file=label)


def _load_table(name, kind, spec, frame, base, units, scene_kind, probs) -> Table | None:
    n_before = len(probs.items)
    fmt = spec.get("format")
    raws: list[RawTable] = []
    if frame is not None and not isinstance(frame, (str, os.PathLike)):
        raw = from_frame(frame, f"<DataFrame {name}>", probs)
        if raw is not None:
            raws.append(raw)
    else:
        spec_path = str(frame) if frame is not None else spec.get("path")
        if spec_path is None:
            probs.add(f"key data.{name}: no path and no DataFrame given for table {name!r}")
            return None
        total = 0
        for p in _resolve_paths(spec_path, base, name, probs):
            raw = read_table(p, fmt, probs)
            if raw is not None:
                total += raw.n_rows
                if total > LIMITS.rows:
                    probs.add(f"table {name!r} has more than {LIMITS.rows} rows in its files")
                    return None
                raws.append(raw)
    if len(probs.items) > n_before or not raws:
        return None
    known = table_columns(kind)
    aliases = dict(spec.get("columns") or {})
    constants = dict(spec.get("constants") or {})
    keep = dict(spec.get("keep") or {})
    ytr = spec.get("y")
    for cname in constants:
        if cname not in known:
            probs.add(f"key data.{name}.constants: {safe(cname)!r} is not a column of a {name} table"
                      f"{did_you_mean(cname, known)} (its columns: {', '.join(known)})")
    if ytr is not None and "y" not in known:
        probs.add(f"key data.{name}.y: distances from a wall are for tables with positions y (a "
                  f"{name} table has the columns {', '.join(known)})")
    if len(probs.items) > n_before:
        return None
    renamed = {src: canon for canon, src in aliases.items()}  # the file's name of an aliased column
    sources = {canon: src for canon, src in aliases.items() if canon != src}
    if ytr is not None:  # the transform's column by the file's name, or by the name it is read as
        src = renamed.get(ytr["column"], ytr["column"])
        sources["y"] = sources.get(src, src)
    multi_file = len(raws) > 1
    parts = []
    files = []
    notes = []
    whole = []  # every row's numbers and profile, before the keep filter (the table's Extent)
    for raw in raws:
        label = raw.label
        fname = Path(label).name if not label.startswith("<") else label
        if raw.n_rows == 0:
            probs.add(f"table {name!r} has a header but no data rows", file=label)
            continue
        cols = _apply_aliases(raw, name, kind, aliases, probs)
        if cols is None:
            continue
        n = raw.n_rows
        rows = np.arange(1, n + 1)
        if ytr is not None:
            src = renamed.get(ytr["column"], ytr["column"])
            if src not in cols:
                probs.add(f"column {safe(ytr['column'])!r} named in data.{name}.y is not in the file"
                          f"{did_you_mean(ytr['column'], raw.names)} (columns found: "
                          f"{', '.join(safe(c) for c in raw.names)})", file=label)
                continue
            vals, bad, missing = to_float(cols[src])
            for i in np.flatnonzero(bad | missing)[:5]:
                probs.add(f"value {safe(cols[src][i])!r} is not a number", file=label, row=i + 1,
                          **named(sources, src))
            if (bad | missing).any():
                continue
            if "y" in cols and src != "y":
                probs.add(f"data.{name}.y computes column 'y' from {safe(ytr['column'])!r}, but the file has "
                          f"a column {safe(aliases.get('y', 'y'))!r} read as 'y' too", file=label)
                continue
            if "n" in cols:
                fix = ""
                layers = safe(sources.get("n", "n"))
                if src == "n":  # what is accepted: the layers read as positions, counted from wall_at
                    fix = (f" (to count the layers from the other end, read the column as positions: "
                           f"data.{name}.columns = {{ y = \"{layers}\" }} with this y"
                           + (", and scale = bead_diameter" if units.get("length", "d") != "d" else "") + ")")
                probs.add(f"data.{name}.y computes the positions from {safe(ytr['column'])!r}, but the table "
                          f"has a column {layers!r}" + (" (read as 'n')" if layers != "n" else "")
                          + f" of layers, which would be used instead: drop one of the two{fix}", file=label)
                continue
            cols["y"] = float(ytr.get("scale", 1.0)) * np.abs(float(ytr.get("wall_at", 0.0)) - vals)
        for cname, value in constants.items():
            if cname in cols:
                probs.add(f"is both in the file and in data.{name}.constants", file=label, **named(sources, cname))
                continue
            cols[cname] = np.full(n, float(value))
        if _missing_required(kind, cols, name, label, probs):
            continue
        # row filter
        keep_mask = np.ones(n, bool)
        for cname, lim in keep.items():
            if cname not in cols and renamed.get(cname) in cols:
                cname = renamed[cname]
            if cname not in cols:
                probs.add(f"column {safe(cname)!r} named in data.{name}.keep is not in the file"
                          f"{did_you_mean(cname, cols)}", file=label)
                continue
            vals, bad, missing = to_float(cols[cname])
            for i in np.flatnonzero(bad)[:5]:
                probs.add(f"value {safe(cols[cname][i])!r} is not a number", file=label, row=i + 1,
                          **named(sources, cname))
            with np.errstate(invalid="ignore"):
                keep_mask &= (vals >= lim.get("min", -math.inf)) & (vals <= lim.get("max", math.inf))
        # numbers of the canonical columns
        use = [c for c in known if c in cols]
        if "n" in cols and "y" in cols and ytr is None:
            use = [c for c in use if c != "y"]
        values = {}
        failed = False
        for c in use:
            vals, bad, missing = to_float(cols[c])
            hits = np.flatnonzero((bad | missing) & keep_mask)
            for i in hits[:5]:
                if bad[i]:
                    probs.add(f"value {safe(cols[c][i])!r} is not a number", file=label, row=i + 1,
                              **named(sources, c))
                else:
                    probs.add("value is missing, NaN or infinite", file=label, row=i + 1, **named(sources, c))
            if len(hits) > 5:
                probs.add(f"{len(hits)} values in all are missing or not numbers", file=label,
                          **named(sources, c))
            failed |= bool(len(hits))
            values[c] = vals
        if failed:
            continue
        _check_values(kind, label, values, keep_mask, rows, sources, probs)
        dropped = int((~keep_mask).sum())
        if dropped == n:
            rng = "; ".join(f"{safe(c)} spans {np.nanmin(to_float(cols[c])[0]):g}..{np.nanmax(to_float(cols[c])[0]):g}"
                            for c in keep if c in cols)
            probs.add(f"data.{name}.keep removes every one of its {n} rows ({rng})", file=label)
            continue
        if dropped:
            notes.append(f"{fname}: {dropped} row(s) outside data.{name}.keep dropped")
        if "profile_id" in cols:
            ids = np.array([_canonical_id(x) for x in cols["profile_id"]], dtype=object)
            has_ids = True
        else:
            ids = np.full(n, Path(label).stem if multi_file else "all", dtype=object)
            has_ids = multi_file
        files.append(label)
        whole.append((values, ids, bool(dropped)))
        parts.append(({c: v[keep_mask] for c, v in values.items()}, ids[keep_mask],
                      np.full(int(keep_mask.sum()), len(files) - 1), rows[keep_mask], has_ids,
                      {c: np.asarray(raw.columns[c])[keep_mask] for c in raw.names}))
    if len(probs.items) > n_before or not parts:
        if not parts and len(probs.items) == n_before:
            probs.add(f"table {name!r} has no usable rows")
        return None
    names = sorted(set().union(*(p[0].keys() for p in parts)), key=lambda c: known.index(c))
    for c in names:
        if not all(c in p[0] for p in parts):
            probs.add(f"column {safe(sources.get(c, c))!r} is in some of the files of table {name!r} but not "
                      "in all")
    if len(probs.items) > n_before:
        return None
    columns = {c: np.concatenate([p[0][c] for p in parts]) for c in names}
    user_names = list(dict.fromkeys(c for p in parts for c in p[5]))
    user = {c: np.concatenate([p[5][c].astype(object) if c in p[5] else np.full(len(p[1]), "", dtype=object)
                               for p in parts]) if len(parts) > 1 else parts[0][5][c] for c in user_names}
    table = Table(name=name, kind=kind, columns=columns, user=user,
                  profile_id=np.concatenate([p[1] for p in parts]), files=files,
                  file_index=np.concatenate([p[2] for p in parts]).astype(int),
                  row=np.concatenate([p[3] for p in parts]).astype(int), notes=notes,
                  error_model=dict(spec.get("error_model") or {}), has_ids=any(p[4] for p in parts),
                  comment_lines=sum(r.comment_lines for r in raws), velocity=spec.get("velocity", "mean"),
                  slip=float(spec["slip"]) if "slip" in spec else None, sources=sources, y_from=ytr)
    if "velocity" in spec and kind not in TABLE_KEY_KINDS["velocity"]:
        probs.add(f"[data.{name}] velocity = {safe(repr(spec['velocity']), 40)}: says what an incline flow "
                  "table's u column measures (mean or surface); this table has no u column")
    if "slip" in spec and (kind not in TABLE_KEY_KINDS["slip"] or spec.get("velocity") != "surface"):
        probs.add(f"[data.{name}] slip = {safe(repr(spec['slip']), 40)}: the basal slip relates surface "
                  "velocities to the depth average; it needs an incline flow table with velocity = \"surface\"")
    table = _finish(table, units, scene_kind, probs)
    if table is None or len(probs.items) > n_before:
        return None
    if any(w[2] for w in whole):
        table = dataclasses.replace(table, extent=_extent(table, whole, units, scene_kind))
    return table


#: a filtered table is sized for the whole one only where it keeps at least 1/EXTENT_FACTOR of
#: it (rows, rows of its largest profile, depth in layers): a filter that keeps a small window
#: of a long table, or drops an outlier far beyond the data, is sized for what it keeps
EXTENT_FACTOR = 4


def _extent(table: Table, whole: list, units, kind_name) -> Extent:
    """The size of ``table`` before its keep filter (:class:`Extent`) from ``whole``, every
    file's ``(numbers by column, profile ids, dropped)`` of all its rows: its rows, the most rows
    of one profile, and the deepest layer of the rows whose numbers are all finite, through the
    scene kind's own preparation (layers from distances y); each only where the kept table
    reaches 1/:data:`EXTENT_FACTOR` of it (else the kept table's own)."""
    ids = np.concatenate([w[1] for w in whole])
    profile_rows = int(np.unique(ids.astype(str), return_counts=True)[1].max())
    kept_profile_rows = max(len(idx) for idx in table.groups.values())
    names = [c for c in whole[0][0] if all(c in w[0] for w in whole)]
    cols = {c: np.concatenate([w[0][c] for w in whole]) for c in names}
    finite = np.logical_and.reduce([np.isfinite(v) for v in cols.values()]) if cols else np.zeros(0, bool)
    n_max = None
    if finite.any() and "n" in table.columns:
        full = Table(name=table.name, kind=table.kind, columns={c: v[finite] for c, v in cols.items()},
                     profile_id=ids[finite], files=list(table.files),
                     file_index=np.zeros(int(finite.sum()), int), row=np.flatnonzero(finite) + 1)
        try:  # the extent only sizes programs: a kind that cannot prepare the dropped rows sizes none
            full = scene_kind(kind_name).prepare_table(full, units, Problems("the table before its keep filter"))
        except Exception:  # noqa: BLE001 (a registered kind's own code, on rows the user filtered out)
            full = None
        if full is not None and "n" in full.columns:
            deep, kept = float(np.max(full.columns["n"])), float(np.max(table.columns["n"]))
            n_max = deep if deep <= min(EXTENT_FACTOR * (kept + 2), LIMITS.layer) else None

    def within(whole_count, kept_count):
        return whole_count if whole_count <= EXTENT_FACTOR * kept_count else kept_count

    return Extent(rows=within(len(ids), table.n_rows), profile_rows=within(profile_rows, kept_profile_rows),
                  n_max=n_max)


def _sort(table: Table) -> Table:
    """Canonical row order: profile (natural order), the kind's keys, then every other column."""
    keys = [c for c in table_spec(table.kind).sort if c in table.columns]
    keys += [c for c in table.columns if c not in keys]
    ranks = {pid: i for i, pid in enumerate(table.ids)}
    pid_rank = np.array([ranks[p] for p in table.profile_id], dtype=np.int64)
    order = np.lexsort([table.columns[c] for c in reversed(keys)] + [pid_rank])
    return table.subset(order)


def _finish(table: Table, units, kind_name, probs) -> Table | None:
    """The scene kind's preparation (:meth:`~granjax.scene.SceneKind.prepare_table`), the
    layer limit, the canonical order, duplicates and the smallest size per profile (the row
    schema's ``x-unique`` and ``x-min-rows``), then the kind's own checks
    (:meth:`~granjax.scene.SceneKind.check_table`)."""
    kind = scene_kind(kind_name)
    table = kind.prepare_table(table, units, probs)
    if table is None:
        return None
    name = table.name
    rules = row_schema(table.kind)
    if "n" in table.columns:
        big = np.flatnonzero(table.columns["n"] > LIMITS.layer)
        for i in big[:5]:
            f, r = table.where(i)
            probs.add(f"layer index {table.columns['n'][i]:g} is beyond the largest layer read "
                      f"({LIMITS.layer}); is the column in layers?", file=f, row=r, **table.named("n"))
        if len(big):
            return None
    table = _sort(table)
    label = ", ".join(safe(f, 160) for f in table.files)
    uniq = [c for c in rules.get("x-unique", []) if c in table.columns]
    together = [c for c in table_spec(table.kind).unique_by if c in table.columns]
    min_rows = int(rules.get("x-min-rows", 2))
    for pid, idx in _profiles(table):
        where = f" profile {safe(pid)!r}" if pid != "all" else ""
        for c in uniq:
            vals = table.columns[c][idx]
            # the canonical order sorts by the unique key first (profiles: theta, h, then z)
            key = np.stack([table.columns[k][idx] for k in (together or [c])], 1)
            same = np.flatnonzero(np.all(np.diff(key, axis=0) == 0, axis=1))
            for k in same[:5]:
                (_, r1), (f2, r2) = table.where(idx[k]), table.where(idx[k + 1])
                probs.add(f"duplicate {'layer' if c == 'n' else c} {c} = {vals[k]:g}{where} "
                          f"(rows {min(r1, r2)}, {max(r1, r2)})", file=f2, row=max(r1, r2), **table.named(c))
        if len(idx) < min_rows:
            f = table.files[int(table.file_index[idx[0]])] if len(idx) else label
            probs.add(f"table {name!r}{where} has {len(idx)} usable row(s); at least {min_rows} "
                      "are needed", file=f)
    kind.check_table(table, units, probs)
    return table


def per_profile(table: Table, column: str, ids) -> tuple[list | None, object]:
    """The user's column ``column`` of ``table`` as one value per profile of ``ids`` (the
    value of its first row), and None; or None and the first profile where the column holds
    more than one value (None and None where a profile has no rows)."""
    values = np.asarray(table.user[column])
    groups = table.groups
    per = []
    for pid in ids:
        idx = groups.get(pid)
        if idx is None or len(idx) == 0:
            return None, None
        first = values[idx[0]]
        if not bool(np.all(values[idx] == first)):
            return None, pid
        per.append(first)
    return per, None


def _plot_x(x, tables, probs) -> None:
    """``[plot] x``: a column of a table with a profile_id holding one value per profile."""
    with_ids = [t for t in tables.values() if t.has_ids]
    users = list(dict.fromkeys(c for t in with_ids for c in t.user))
    if x not in users:
        probs.add(f"key plot.x: {safe(x)!r} is not a column of a table with a profile_id"
                  f"{did_you_mean(x, users)} (" + (f"columns: {', '.join(safe(c) for c in users[:20])}"
                                                  if users else "no table of this scene has several profiles")
                  + "); plot.x names the per-run column to plot the profiles' parameters against")
        return
    for t in with_ids:
        if x not in t.user:
            continue
        per, varies = per_profile(t, x, t.ids)
        if varies is None:
            continue
        idx = t.groups[varies]
        vals = list(dict.fromkeys(str(v) for v in np.asarray(t.user[x])[idx]))
        runs = [c for c in t.user if c not in (x, t.sources.get("profile_id"))
                and per_profile(t, c, t.ids)[0] is not None]
        probs.add(f"key plot.x: column {safe(x)!r} of table {t.name!r} varies within profile {safe(varies)!r} "
                  f"({len(vals)} values: {', '.join(safe(v, 40) for v in vals[:4])}"
                  f"{', ...' if len(vals) > 4 else ''}); the profiles' summary plots one value per profile "
                  "against it: name a column with one value per profile"
                  + (f" ({', '.join(safe(c) for c in runs[:8])})" if runs else ""))
        return


def _profiles(table: Table):
    """``(profile id, row indices)`` of every profile, in the natural order of the ids."""
    groups = table.groups
    return [(pid, groups[pid]) for pid in table.ids]


def no_flow(table: Table, pid, v, column: str, probs) -> None:
    """A velocity profile with no positive velocity at all: no flow a model could describe
    (``column``: granjax's name of the velocity column; the message gives the file's)."""
    if len(v) and not np.any(v > 0):
        where = f" profile {safe(pid)!r}" if pid != "all" else ""
        what = "zero" if np.all(v == 0) else "zero or negative"
        idx = table.groups.get(pid, ())
        files = ", ".join(safe(table.files[i], 160) for i in sorted(set(table.file_index[idx])))
        probs.add(f"table {table.name!r}{where}: every velocity is {what}; the model describes "
                  "a flowing layer (v > 0 next to the moving wall or at the surface)", file=files,
                  **table.named(column))
