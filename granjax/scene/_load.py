"""Reading a scene (TOML file or dict) and its tables into checked, canonical form.

Everything a user can get wrong is collected as a *problem* (file, row, column, message) and
reported together as one :class:`~granjax.DataError` whose message is a single paragraph. Rows
are counted from 1 after the header line (row 1 is line 2 of a CSV file).
"""

from __future__ import annotations

import dataclasses
import difflib
import glob as _glob
import math
import os
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .._errors import DataError
from ._schemas import TABLE_KINDS, validator

__all__ = ["Scene", "Table", "load_scene", "Problems"]

LENGTH_UNITS_M = {"um": 1e-6, "mm": 1e-3, "cm": 1e-2, "m": 1.0}
VELOCITY_UNITS_MS = {"mm/s": 1e-3, "cm/s": 1e-2, "m/s": 1.0}
_MAX_LISTED = 12


class Problems:
    """Collects input problems; :meth:`raise_if_any` raises one DataError listing them all."""

    def __init__(self, context: str):
        self.context = context
        self.items: list[str] = []

    def add(self, message: str, *, file: str | None = None, row: int | None = None,
            column: str | None = None) -> None:
        where = []
        if file:
            where.append(str(file))
        if row is not None:
            where.append(f"row {row}")
        if column is not None:
            where.append(f"column {column!r}")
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


@dataclasses.dataclass
class Table:
    """One checked data table in canonical column names.

    ``df`` holds the canonical numeric columns, ``profile_id`` (always present: ``"all"`` for a
    single profile), ``_file`` (source file name) and ``_row`` (source row, from 1).
    """

    name: str
    kind: str
    df: pd.DataFrame
    files: list[str]
    notes: list[str] = dataclasses.field(default_factory=list)
    error_model: dict | None = None

    @property
    def n_profiles(self) -> int:
        return int(self.df["profile_id"].nunique())

    @property
    def multi(self) -> bool:
        return self.n_profiles > 1


@dataclasses.dataclass
class Scene:
    kind: str
    path: Path | None
    base_dir: Path
    raw: dict
    tables: dict[str, Table]
    units: dict
    options: dict
    parameters: dict
    title: str | None = None

    @property
    def label(self) -> str:
        return str(self.path) if self.path is not None else "<scene dict>"

    def option(self, key, default=None):
        if key in self.raw:
            return self.raw[key]
        return self.options.get(key, default)


# --------------------------------------------------------------------------------------------
# scene file


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise DataError(f"Scene file {path} does not exist.") from None
    except IsADirectoryError:
        raise DataError(f"Scene path {path} is a directory; give the scene .toml file.") from None
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"Scene file {path} is not valid TOML: {exc}.") from None
    except OSError as exc:
        raise DataError(f"Scene file {path} cannot be read: {exc.strerror}.") from None


def _schema_problems(raw: dict, label: str) -> Problems:
    probs = Problems(f"scene {label}")
    for err in sorted(validator("scene").iter_errors(raw), key=lambda e: list(map(str, e.path))):
        key = ".".join(str(p) for p in err.absolute_path) or "(top level)"
        msg = err.message
        if err.validator == "enum":
            allowed = ", ".join(repr(x) for x in err.validator_value)
            msg = f"{err.instance!r} is not allowed (allowed: {allowed})"
            if key.startswith("units."):
                msg = f"unknown unit {err.instance!r} (known: {allowed})"
        elif err.validator == "additionalProperties":
            known = list(err.schema.get("properties", {}))
            extra = [k for k in err.instance if k not in known]
            hints = []
            for k in extra:
                close = difflib.get_close_matches(k, known, n=1)
                hints.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
            msg = f"unknown key(s) {', '.join(hints)}; known keys: {', '.join(known)}"
        elif err.validator == "oneOf" and key.startswith("parameters."):
            msg = ("a parameter is a number or a table { value = ..., min = ..., max = ..., "
                   f"vary = true|false }}, got {err.instance!r}")
        probs.add(f"key {key}: {msg}")
    return probs


def load_scene(scene, data: dict | None = None, *, base_dir=None) -> Scene:
    """Read and check a scene: a path to a TOML file, or the same content as a dict.

    ``data`` maps table names (``"velocity"``, ``"flow"``, ...) to pandas DataFrames (or paths)
    that replace, or supply, the tables' ``path``. Relative paths are resolved against the scene
    file's folder (``base_dir``, or the current directory, for a dict).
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
        raise DataError(f"A scene is a path to a TOML file or a dict, got {type(scene).__name__}.")
    label = str(path) if path is not None else "<scene dict>"
    data = dict(data or {})
    raw_data = dict(raw.get("data", {}) or {})
    for name in data:
        raw_data.setdefault(name, {})
    if raw_data is not raw.get("data"):
        raw = {**raw, "data": raw_data}
    _schema_problems(raw, label).raise_if_any()

    kind = raw["scene"]
    probs = Problems(f"scene {label}")
    allowed = TABLE_KINDS[kind]
    for name in raw["data"]:
        if name not in allowed:
            probs.add(f"key data.{name}: a {kind} scene has no table {name!r} "
                      f"(its tables: {', '.join(allowed)})")
    if kind == "couette":
        for key in ("xi_family", "froude", "angle_factor"):
            if key in raw:
                probs.add(f"key {key}: is an incline option, not used by a couette scene")
    else:
        if "fidelity" in raw:
            probs.add("key fidelity: is a couette option, not used by an incline scene")
    probs.raise_if_any()

    units = _check_units(kind, dict(raw.get("units", {})), raw["data"], probs)
    probs.raise_if_any()

    tables: dict[str, Table] = {}
    for name, spec in raw["data"].items():
        tables[name] = _load_table(name, allowed[name], spec, data.get(name), base, units, kind, probs)
    probs.raise_if_any()
    return Scene(kind=kind, path=path, base_dir=base, raw=raw, tables=tables, units=units,
                 options=dict(raw.get("options", {})), parameters=dict(raw.get("parameters", {})),
                 title=raw.get("title"))


def _check_units(kind, units, tables, probs) -> dict:
    length = units.get("length", "d")
    units["length"] = length
    if kind == "couette":
        units.setdefault("velocity", "arbitrary")
        return units
    # incline: g in the data's own units, so that Fr = u / sqrt(g_eff h [cos theta])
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
        if vel == "arbitrary":
            units["g_eff"] = None
        else:
            units["g_eff"] = g * LENGTH_UNITS_M[length] / VELOCITY_UNITS_MS[vel] ** 2
    if units.get("g_eff") is None and "flow" in tables:
        probs.add("key units.velocity: a flow table needs a velocity unit (the Froude number is "
                  "dimensionless), not 'arbitrary'")
    return units


# --------------------------------------------------------------------------------------------
# tables


def _read_one(path: Path, fmt: str | None, probs: Problems) -> pd.DataFrame | None:
    fmt = fmt or ("parquet" if path.suffix.lower() in (".parquet", ".pq") else "csv")
    try:
        if fmt == "parquet":
            return pd.read_parquet(path)
        return pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True,
                           comment="#")
    except FileNotFoundError:
        probs.add("file does not exist", file=path)
    except ImportError:
        probs.add("reading Parquet needs pyarrow (pip install 'granjax[parquet]')", file=path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, OSError,
            ValueError) as exc:
        probs.add(f"cannot be read as {fmt}: {str(exc).strip().splitlines()[0]}", file=path)
    return None


def _resolve_paths(spec_path, base: Path) -> list[Path]:
    items = [spec_path] if isinstance(spec_path, str) else list(spec_path)
    out: list[Path] = []
    for item in items:
        p = Path(item)
        p = p if p.is_absolute() else base / p
        if any(ch in item for ch in "*?["):
            hits = sorted(Path(h) for h in _glob.glob(str(p)))
            out.extend(hits if hits else [p])
        else:
            out.append(p)
    return out


def _to_number(series: pd.Series):
    """(numeric values, mask of non-numeric entries, mask of missing/NaN entries)."""
    if pd.api.types.is_numeric_dtype(series):
        vals = series.astype(float)
        missing = ~np.isfinite(vals.to_numpy()) if len(vals) else np.zeros(0, bool)
        return vals, np.zeros(len(series), bool), missing
    text = series.astype(str).str.strip()
    missing = text.str.lower().isin(["", "nan", "na", "n/a", "null", "none", "inf", "-inf"]).to_numpy()
    vals = pd.to_numeric(text.where(~missing, None), errors="coerce")
    bad = vals.isna().to_numpy() & ~missing
    vals = vals.astype(float)
    missing = missing | (~bad & ~np.isfinite(vals.to_numpy()))
    return vals, bad, missing


def _load_table(name, kind, spec, frame, base, units, scene_kind, probs) -> Table | None:
    row_schema = validator(kind).schema
    props = row_schema["properties"]
    fmt = spec.get("format")
    frames: list[tuple[str, pd.DataFrame]] = []
    if frame is not None and not isinstance(frame, (str, os.PathLike)):
        if not isinstance(frame, pd.DataFrame):
            probs.add(f"data[{name!r}] must be a pandas DataFrame or a path, got {type(frame).__name__}")
            return None
        frames.append((f"<DataFrame {name}>", frame.copy()))
    else:
        spec_path = str(frame) if frame is not None else spec.get("path")
        if spec_path is None:
            probs.add(f"key data.{name}: no path and no DataFrame given for table {name!r}")
            return None
        for p in _resolve_paths(spec_path, base):
            df = _read_one(p, fmt, probs)
            if df is not None:
                frames.append((str(p), df))
    if not frames:
        return None
    columns = dict(spec.get("columns") or {})
    constants = dict(spec.get("constants") or {})
    keep = dict(spec.get("keep") or {})
    ytr = spec.get("y")
    parts = []
    multi_file = len(frames) > 1
    n_before = len(probs.items)
    for label, df in frames:
        fname = Path(label).name if not label.startswith("<") else label
        df.columns = [str(c).strip() for c in df.columns]
        # aliases: canonical = name in the file
        for canon, src in columns.items():
            if src not in df.columns:
                probs.add(f"column {src!r} named in data.{name}.columns (for {canon!r}) is not in "
                          f"the file (columns found: {', '.join(df.columns)})", file=label)
                continue
            if canon in df.columns and canon != src:
                df = df.drop(columns=[canon])
            df = df.rename(columns={src: canon})
        if ytr is not None:
            src = ytr["column"]
            if src not in df.columns:
                probs.add(f"column {src!r} named in data.{name}.y is not in the file (columns found: "
                          f"{', '.join(df.columns)})", file=label)
            else:
                vals, bad, missing = _to_number(df[src])
                for i in np.flatnonzero(bad | missing):
                    probs.add(f"value {df[src].iloc[i]!r} is not a number", file=label, row=i + 1, column=src)
                wall = float(ytr.get("wall_at", 0.0))
                df["y"] = float(ytr.get("scale", 1.0)) * (wall - vals).abs()
        for cname, value in constants.items():
            if cname in df.columns:
                probs.add(f"column {cname!r} is both in the file and in data.{name}.constants", file=label)
            df[cname] = value
        if "profile_id" not in df.columns:
            df["profile_id"] = Path(label).stem if multi_file else "all"
        df["_file"] = label
        df["_row"] = np.arange(1, len(df) + 1)
        # required columns
        missing_cols = [c for c in row_schema.get("required", []) if c not in df.columns]
        either = row_schema.get("x-one-of-columns")
        if either and not any(c in df.columns for c in either):
            missing_cols.append(" or ".join(either))
        if missing_cols:
            found = [c for c in df.columns if not c.startswith("_") and c != "profile_id"]
            hints = []
            for c in missing_cols:
                base_name = c.split(" or ")[0]
                close = difflib.get_close_matches(base_name, found, n=1, cutoff=0.4) or [
                    f for f in found if f.lower().startswith(base_name.lower())][:1]
                hints.append(f"{c!r}" + (f" (is {close[0]!r} it? map it with data.{name}.columns = "
                                         f"{{ {c.split(' or ')[0]} = \"{close[0]}\" }})" if close else ""))
            probs.add(f"missing required column(s) {', '.join(hints)}; columns found: "
                      f"{', '.join(found) or '(none)'}", file=label)
            continue
        # numbers: schema columns and filter columns
        numeric_cols = [c for c in props if c in df.columns and c != "profile_id"]
        if either and "n" in df.columns and "y" in df.columns:
            numeric_cols = [c for c in numeric_cols if c != "y"]
        keep_mask = np.ones(len(df), bool)
        for cname, lim in keep.items():
            if cname not in df.columns:
                probs.add(f"column {cname!r} named in data.{name}.keep is not in the file", file=label)
                continue
            vals, bad, missing = _to_number(df[cname])
            for i in np.flatnonzero(bad):
                probs.add(f"value {df[cname].iloc[i]!r} is not a number", file=label, row=i + 1, column=cname)
            v = vals.to_numpy()
            with np.errstate(invalid="ignore"):
                keep_mask &= (v >= lim.get("min", -math.inf)) & (v <= lim.get("max", math.inf))
        for c in numeric_cols:
            vals, bad, missing = _to_number(df[c])
            for i in np.flatnonzero((bad | missing) & keep_mask):
                raw = df[c].iloc[i]
                if bad[i]:
                    probs.add(f"value {raw!r} is not a number", file=label, row=i + 1, column=c)
                else:
                    probs.add("value is missing, NaN or infinite", file=label, row=i + 1, column=c)
            df[c] = vals
        dropped = int((~keep_mask).sum())
        df = df[keep_mask]
        part_notes = []
        if dropped:
            part_notes.append(f"{fname}: {dropped} row(s) outside data.{name}.keep dropped")
        df.attrs["notes"] = part_notes
        parts.append(df)
    if len(probs.items) > n_before or not parts:
        return None
    df = pd.concat(parts, ignore_index=True) if len(parts) > 1 else parts[0].reset_index(drop=True)
    notes = [n for p in parts for n in p.attrs.get("notes", [])]
    # row-level schema rules (bounds, integers, positive errors)
    v = validator(kind)
    cols = [c for c in props if c in df.columns]
    for rec in df[cols + ["_file", "_row"]].to_dict("records"):
        f, r = rec.pop("_file"), rec.pop("_row")
        if isinstance(rec.get("profile_id"), float) and math.isnan(rec["profile_id"]):
            rec["profile_id"] = "nan"
        for err in v.iter_errors(rec):
            col = err.absolute_path[0] if err.absolute_path else None
            msg = err.message
            if col is not None and col.endswith("_err") and err.validator in ("exclusiveMinimum", "minimum"):
                msg = f"error bar {err.instance!r} must be > 0"
            elif err.validator == "multipleOf":
                msg = f"layer index {err.instance!r} is not an integer"
            elif err.validator in ("minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum"):
                msg = f"value {err.instance!r} out of range ({err.validator} {err.validator_value})"
            probs.add(msg, file=f, row=int(r), column=col)
    if len(probs.items) > n_before:
        return None
    # Couette: layers from distances
    if scene_kind == "couette" and "n" not in df.columns:
        if units["length"] != "d" and "bead_diameter" not in units:
            probs.add(f"distances y are in {units['length']!r}: give units.bead_diameter (the layer "
                      "thickness, in the same unit) to turn them into layers n", file=files_label(df))
            return None
        bd = 1.0 if units["length"] == "d" else float(units["bead_diameter"])
        df["n"] = df["y"] / bd
        frac = np.abs(df["n"] - np.round(df["n"]))
        if np.all(frac < 1e-6):
            df["n"] = np.round(df["n"])
        else:
            notes.append(f"{name}: distances y are not whole layers; the model is evaluated at "
                         "fractional layer positions n = y / bead_diameter")
    # incline profiles: keep 0 <= z <= h
    if kind == "profile":
        inside = (df["z"] >= 0) & (df["z"] <= df["h"])
        if (~inside).any():
            notes.append(f"{name}: {int((~inside).sum())} row(s) with z < 0 or z > h (outside the "
                         "flowing layer) dropped")
        df = df[inside].reset_index(drop=True)
    # duplicates and table size, per profile
    uniq = row_schema.get("x-unique", [])
    min_rows = int(row_schema.get("x-min-rows", 2))
    for pid, g in df.groupby("profile_id", sort=False):
        for c in uniq:
            if c not in g.columns:
                continue
            dup = g[g.duplicated(c, keep=False)]
            for val, gg in dup.groupby(c):
                rows = ", ".join(str(int(x)) for x in gg["_row"])
                probs.add(f"duplicate {'layer' if c == 'n' else c} {c} = {val:g} (rows {rows})",
                          file=gg["_file"].iloc[0], row=int(gg["_row"].iloc[1]), column=c)
        if len(g) < min_rows:
            where = g["_file"].iloc[0] if len(g) else name
            probs.add(f"table {name!r}" + (f" profile {pid!r}" if pid != "all" else "") +
                      f" has {len(g)} usable row(s); at least {min_rows} are needed", file=where)
    if len(probs.items) > n_before:
        return None
    files = sorted({str(x) for x in df["_file"]})
    table = Table(name=name, kind=kind, df=df, files=files, notes=notes)
    table.error_model = dict(spec.get("error_model") or {})
    return table


def files_label(df) -> str:
    return ", ".join(sorted({str(x) for x in df["_file"]}))


def table_error_column(table: Table) -> str:
    return {"couette_velocity": "v_err", "couette_density": "rho_err", "incline_flow": "u_err",
            "h_stop": "h_stop_err", "h_start": "h_start_err", "profile": "v_err"}[table.kind]


def table_value_column(table: Table) -> str:
    return {"couette_velocity": "v", "couette_density": "rho", "incline_flow": "u",
            "h_stop": "h_stop", "h_start": "h_start", "profile": "v"}[table.kind]


def sigmas(table: Table, values: np.ndarray, group: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """One-sigma errors of a table's values and the rule that produced them.

    With an error column: those errors (``absolute_sigma = True``). Without one, the documented
    rule ``sigma = sqrt((relative*|value|)^2 + floor^2)`` with the table's ``error_model``
    (defaults below) and ``absolute_sigma = False``: the errors only weight the points, their
    common scale is estimated from the scatter (the covariance is multiplied by redchi).

    Defaults: velocity tables (Couette ``v``, incline ``v``, ``u``): ``relative = 0.05``,
    ``floor = "auto"`` = 1.4826 x median |value| of the deepest quarter of each profile (at
    least 3 points; Couette: largest n; incline profiles: smallest z), i.e. the deep creeping
    layers set the noise level. Points at or below zero are therefore weighted by the floor and
    never take a logarithm. Incline flow ``u``, ``h_stop``, ``h_start``: ``relative = 0.05``,
    ``floor = 0`` (relative errors). Density: ``relative = 0``, ``floor = 1`` (equal weights,
    scale from the scatter).
    """
    col = table_error_column(table)
    if col in table.df.columns:
        return table.df[col].to_numpy(float), {"rule": f"column {col}", "absolute_sigma": True}
    em = dict(table.error_model or {})
    d_rel, d_floor = {"couette_velocity": (0.05, "auto"), "profile": (0.05, "auto"),
                      "incline_flow": (0.05, 0.0), "h_stop": (0.05, 0.0), "h_start": (0.05, 0.0),
                      "couette_density": (0.0, 1.0)}[table.kind]
    rel = float(em.get("relative", d_rel))
    floor = em.get("floor", d_floor)
    if floor != "auto" and rel == 0 and float(floor) == 0:
        floor = 1.0
    vals = np.abs(np.asarray(values, float))
    if floor == "auto":
        floors = np.zeros_like(vals)
        group = np.zeros(len(vals), int) if group is None else group
        depth = table.df["n"].to_numpy(float) if "n" in table.df.columns else (
            -table.df["z"].to_numpy(float) if "z" in table.df.columns else None)
        for gid in np.unique(group):
            idx = np.flatnonzero(group == gid)
            if depth is not None:
                idx = idx[np.argsort(depth[idx])]
            deep = idx[-max(3, len(idx) // 4):]
            f = 1.4826 * float(np.median(vals[deep]))
            if not f > 0:
                f = 1e-3 * float(np.max(vals[idx])) or 1e-12
            floors[idx] = f
        sig = np.sqrt((rel * vals) ** 2 + floors ** 2)
        floor_desc = sorted(set(float(f"{x:.4g}") for x in floors))
        floor_desc = floor_desc[0] if len(floor_desc) == 1 else floor_desc
        rule = (f"no {col} column: sigma = sqrt(({rel:g} |{table_value_column(table)}|)^2 + floor^2), "
                f"floor = 1.4826 median|{table_value_column(table)}| of the deepest quarter = {floor_desc}")
    else:
        sig = np.sqrt((rel * vals) ** 2 + float(floor) ** 2)
        floor_desc = float(floor)
        rule = (f"no {col} column: sigma = sqrt(({rel:g} |{table_value_column(table)}|)^2 + "
                f"{float(floor):g}^2)")
    return sig, {"rule": rule, "relative": rel, "floor": floor_desc, "absolute_sigma": False}


def as_builtin(x: Any):
    """numpy scalars/arrays -> JSON-serialisable builtins (NaN/inf -> None)."""
    if isinstance(x, dict):
        return {str(k): as_builtin(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [as_builtin(v) for v in x]
    if isinstance(x, (np.ndarray,)):
        return as_builtin(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    if hasattr(x, "shape") and getattr(x, "shape", None) == ():
        return as_builtin(np.asarray(x).item())
    return x
