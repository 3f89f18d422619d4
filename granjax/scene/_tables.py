"""Reading table files safely: regular files only, bounded size and rows, checked before any
allocation; text with its header checked for duplicate and empty names.

Nothing here imports JAX (``granjax validate`` and argument errors must start fast) or pandas for
ordinary tables: CSV files up to :data:`SMALL_CSV_BYTES` are read with the standard library's
``csv`` module (importing pandas takes longer than reading and checking a lab table), larger
ones with pandas' C parser, Parquet with pyarrow. Every reader returns a :class:`RawTable` of
column arrays (strings, or numbers where the format stores numbers), rows counted from 1 after
the header.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import re
import stat
from pathlib import Path

import numpy as np

from .._text import safe

__all__ = ["LIMITS", "RawTable", "read_table", "from_frame", "to_float", "check_readable_file"]


@dataclasses.dataclass(frozen=True)
class Limits:
    """Input limits, generous for real data, checked before anything is allocated for them."""

    file_bytes: int = 1 << 28  #: largest table file (256 MiB)
    rows: int = 2_000_000  #: most rows in one table (all its files together), whatever the line endings
    cells: int = 20_000_000  #: most cells (rows x columns) of one table file, checked before reading it
    layer: int = 1_000_000  #: largest Couette layer index n (and options.wall_at)
    scene_bytes: int = 1 << 20  #: largest scene file (1 MiB)
    files: int = 100_000  #: most files a table's path/glob may name
    columns: int = 1_000  #: most columns in one table file
    glob_dirs: int = 10_000  #: most folders a table's glob pattern may walk
    glob_entries: int = 1_000_000  #: most folder entries a table's glob pattern may look at
    toml_depth: int = 32  #: deepest nesting of a scene file's tables, arrays and dotted keys
    toml_token: int = 1_024  #: longest bare key or value (outside quotes) in a scene file
    name_chars: int = 1_000  #: longest column name in a table's header
    header_bytes: int = 1 << 16  #: longest header line (and comment lines before it) of a CSV file


LIMITS = Limits()

#: CSV files up to this size are parsed by the ``csv`` module, larger ones by pandas.
SMALL_CSV_BYTES = 16 << 20


@dataclasses.dataclass
class RawTable:
    """One file's columns as read: ``columns[name]`` is a 1-D array (object array of str, or
    float/int), ``n_rows`` data rows (row 1 = the first line after the header)."""

    label: str
    names: list
    columns: dict
    n_rows: int
    comment_lines: int = 0


def _kind_of(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def check_readable_file(path: Path, probs, what: str = "file", max_bytes: int | None = None):
    """``os.stat`` of ``path`` (symlinks followed) if it is a readable regular file within the
    size limit, else ``None`` with the problem recorded. Never opens anything else: a FIFO or a
    device would block or never end."""
    max_bytes = LIMITS.file_bytes if max_bytes is None else max_bytes
    try:
        st = os.stat(path)
    except FileNotFoundError:
        probs.add(f"{what} does not exist", file=path)
        return None
    except PermissionError:
        probs.add(f"{what} cannot be read (permission denied)", file=path)
        return None
    except OSError as exc:
        probs.add(f"{what} cannot be read ({safe(exc.strerror or exc)})", file=path)
        return None
    if not stat.S_ISREG(st.st_mode):
        probs.add(f"{what} is {_kind_of(st.st_mode)}, not a regular file; only regular files are "
                  "read", file=path)
        return None
    if st.st_size > max_bytes:
        probs.add(f"{what} is {st.st_size / 2**20:.0f} MiB; files larger than "
                  f"{max_bytes / 2**20:.0f} MiB are not read", file=path)
        return None
    if not os.access(path, os.R_OK):
        probs.add(f"{what} cannot be read (permission denied)", file=path)
        return None
    return st


def _count_lines(path: Path, stop: int) -> int:
    """Line breaks in the file, whatever their kind (``\\n``, ``\\r\\n`` or a lone ``\\r``, old
    Mac files), counted in chunks (stops counting beyond ``stop``)."""
    count = 0
    last = b""
    with open(path, "rb") as f:
        while count <= stop:
            chunk = f.read(1 << 22)
            if not chunk:
                break
            crlf = chunk.count(b"\r\n") + (last == b"\r" and chunk[:1] == b"\n")
            count += chunk.count(b"\n") + chunk.count(b"\r") - crlf
            last = chunk[-1:]
    return count


def _is_comment(cells) -> bool:
    """A comment line: only before the header, a line whose first cell starts with ``#``."""
    return bool(cells) and cells[0].lstrip().startswith("#")


def _wrong_format_hint(text: str, names) -> str:
    """Why a header of one column may be a file of another dialect (for the message)."""
    first = text.lstrip("\ufeff").split("\n", 1)[0]
    if len(names) == 1:
        if "\t" in first:
            return ("; the header has tabs: a tab-separated file (TSV) is read with "
                    "format = \"tsv\" in its data table")
        if ";" in first:
            return ("; the header has semicolons: a CSV of the European kind (';' between fields, "
                    "decimal commas) is read with format = \"csv;\" in its data table")
    return ""


def _title_above(names, cells) -> bool:
    """Whether the first line (read as the header, ``names``) looks like a title above the
    real header, the next line (``cells``): one field, or fewer fields than the next line and
    text (a name with a space, "PIV run 12, camera A", or a next line of no numbers: a header)."""
    if len(names) == 1:
        return True
    if len(cells) <= len(names):
        return False
    return any(" " in n for n in names) or not any(_NUMBER.fullmatch(c.strip()) for c in cells)


def _check_header(names, label, probs) -> bool:
    ok = True
    if len(names) > LIMITS.columns:
        probs.add(f"has {len(names)} columns; at most {LIMITS.columns} are read", file=label)
        return False
    seen: dict[str, int] = {}
    for i, name in enumerate(names, 1):
        if len(name) > LIMITS.name_chars:
            probs.add(f"header column {i} is a name of {len(name):,} characters; names of more than "
                      f"{LIMITS.name_chars} are not read (is the first line a header?)", file=label)
            ok = False
        elif not name:
            probs.add(f"header column {i} has no name", file=label)
            ok = False
        elif name in seen:
            probs.add(f"column name {safe(name)!r} appears twice in the header (columns "
                      f"{seen[name]} and {i}); every column needs its own name", file=label)
            ok = False
        else:
            seen[name] = i
    return ok


def _decode(raw: bytes, label, probs) -> str | None:
    head = raw[:1 << 16]
    if head.startswith(b"PK\x03\x04") or head.startswith(b"\xd0\xcf\x11\xe0"):
        probs.add("is a spreadsheet (Excel) file, not a CSV text table: export it as CSV (UTF-8)",
                  file=label)
        return None
    if head.startswith((b"\xff\xfe", b"\xfe\xff")) or (b"\x00" in head and head[1::2].count(0) > len(head) // 4):
        probs.add("is UTF-16 text; granjax reads UTF-8: save the table as UTF-8 (in Excel: "
                  "'CSV UTF-8'), or convert it with iconv -f UTF-16 -t UTF-8", file=label)
        return None
    if b"\x00" in head:
        probs.add("is a binary file (NUL bytes), not a CSV text table", file=label)
        return None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        probs.add(f"is not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})", file=label)
        return None


_DIALECTS = {"csv": ",", "csv;": ";", "tsv": "\t"}


def _read_csv_small(path: Path, label: str, probs, delimiter: str = ",") -> RawTable | None:
    with open(path, "rb") as f:
        text = _decode(f.read(), label, probs)
    if text is None:
        return None
    if len(text) > LIMITS.header_bytes and not re.search(r"[\r\n]", text[:LIMITS.header_bytes]):
        probs.add(f"has no line break in its first {LIMITS.header_bytes // 1024} KiB: the header "
                  "line is longer than granjax reads (is it a CSV table?)", file=label)
        return None
    reader = csv.reader(io.StringIO(text, newline=""), skipinitialspace=True, delimiter=delimiter)
    names = None
    rows = []
    bad = 0
    comments = 0
    try:
        for cells in reader:
            if not cells or all(not c.strip() for c in cells):
                continue
            if names is None:
                if _is_comment(cells):
                    comments += 1
                    continue
                names = [c.strip() for c in cells]
                while names and not names[-1]:  # a trailing comma in the header
                    names.pop()
                if not _check_header(names, label, probs):
                    return None
                if len(names) * max(_count_lines(path, LIMITS.rows + 1) - comments, 0) > LIMITS.cells:
                    probs.add(f"has more than {LIMITS.cells} cells ({len(names)} columns); larger "
                              "tables are not read", file=label)
                    return None
                continue
            if len(cells) > len(names) and not any(c.strip() for c in cells[len(names):]):
                cells = cells[:len(names)]
            if len(cells) != len(names):
                bad += 1
                if bad <= 3:
                    hint = _wrong_format_hint(text, names) if len(names) == 1 else ""
                    if not hint and not rows and _title_above(names, cells):
                        hint = ("; the first line has " + ("one field" if len(names) == 1 else
                                                           f"{len(names)} fields and the next {len(cells)}")
                                + ": is it a title above the header? Remove it, or start it with '#' "
                                "(a comment line before the header)")
                    probs.add(f"has {len(cells)} field(s) where the header has {len(names)}{hint}",
                              file=label, row=len(rows) + 1)
                rows.append(None)
                continue
            rows.append(cells)
    except csv.Error as exc:
        probs.add(f"cannot be read as CSV ({safe(exc)})", file=label, row=len(rows) + 1)
        return None
    if names is None:
        probs.add("is empty (no header line)", file=label)
        return None
    if bad:
        if bad > 3:
            probs.add(f"{bad} rows in all have the wrong number of fields", file=label)
        return None
    cols = {}
    for j, name in enumerate(names):
        col = np.empty(len(rows), dtype=object)
        col[:] = [r[j] for r in rows]
        cols[name] = col
    if len(names) == 1 and rows:
        hint = _wrong_format_hint(text, names)
        if hint:
            probs.add(f"has a single column {safe(names[0], 60)!r}{hint}", file=label)
            return None
    if delimiter == ";":
        for name in names:  # decimal commas
            cols[name] = np.array([c.replace(",", ".") if isinstance(c, str) else c for c in cols[name]],
                                  dtype=object)
    return RawTable(label, names, cols, len(rows), comments)


def _read_csv_large(path: Path, label: str, probs, delimiter: str = ",") -> RawTable | None:
    import pandas as pd  # only for large files: its C parser keeps numbers as float arrays

    with open(path, "rb") as f:
        head = f.read(LIMITS.header_bytes)
    text = _decode(head, label, probs)
    if text is None:
        return None
    if "\n" not in text and "\r" not in text:
        probs.add(f"has no line break in its first {LIMITS.header_bytes // 1024} KiB: the header "
                  "line is longer than granjax reads (is it a CSV table?)", file=label)
        return None
    names = None
    skip = 0  # lines before the header: blank or comments
    for cells in csv.reader(io.StringIO(text, newline=""), skipinitialspace=True, delimiter=delimiter):
        if cells and not _is_comment(cells) and any(c.strip() for c in cells):
            names = [c.strip() for c in cells]
            break
        skip += 1
    if names is None:
        probs.add("is empty (no header line)", file=label)
        return None
    comments = skip
    while names and not names[-1]:
        names.pop()
    if not _check_header(names, label, probs):
        return None
    if len(names) * _count_lines(path, LIMITS.rows + 1) > LIMITS.cells:
        probs.add(f"has more than {LIMITS.cells} cells ({len(names)} columns); larger tables are "
                  "not read", file=label)
        return None
    hint = _wrong_format_hint(text, names)
    if hint:
        probs.add(f"has a single column {safe(names[0], 60)!r}{hint}", file=label)
        return None
    try:
        df = pd.read_csv(path, skiprows=skip, sep=delimiter, skipinitialspace=True, keep_default_na=False,
                         na_filter=False, encoding="utf-8-sig", engine="c", low_memory=False,
                         decimal="," if delimiter == ";" else ".", usecols=range(len(names)))
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError,
            OSError) as exc:
        probs.add(f"cannot be read as CSV ({safe(str(exc).strip().splitlines()[0])})", file=label)
        return None
    cols = {name: df.iloc[:, j].to_numpy() for j, name in enumerate(names)}
    return RawTable(label, names, cols, len(df), comments)


def _read_parquet(path: Path, label: str, probs) -> RawTable | None:
    try:
        import pyarrow.parquet as pq
    except ImportError:
        probs.add("reading Parquet needs pyarrow (pip install 'granjax[parquet]')", file=label)
        return None
    try:
        meta = pq.read_metadata(path)  # the footer only: counts before any column is read
        if meta.num_rows > LIMITS.rows:
            probs.add(f"has {meta.num_rows} rows; at most {LIMITS.rows} are read", file=label)
            return None
        if meta.num_columns > LIMITS.columns:
            probs.add(f"has {meta.num_columns} columns; at most {LIMITS.columns} are read", file=label)
            return None
        if meta.num_rows * meta.num_columns > LIMITS.cells:
            probs.add(f"has {meta.num_rows} rows x {meta.num_columns} columns; tables of more than "
                      f"{LIMITS.cells} cells are not read", file=label)
            return None
        table = pq.read_table(path)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises many types for corrupt files
        probs.add(f"cannot be read as Parquet ({safe(type(exc).__name__)}: "
                  f"{safe(str(exc).splitlines()[0] if str(exc) else '')})", file=label)
        return None
    names = [str(n).strip() for n in table.column_names]
    if not _check_header(names, label, probs):
        return None
    cols = {}
    for name, col in zip(names, table.columns):
        arr = col.to_numpy(zero_copy_only=False)
        cols[name] = arr if arr.dtype.kind in "fiub" else np.asarray(arr, dtype=object)
    return RawTable(label, names, cols, table.num_rows)


def read_table(path: Path, fmt: str | None, probs) -> RawTable | None:
    """Read one table file (CSV or Parquet) into a :class:`RawTable`, or record why not."""
    label = str(path)
    st = check_readable_file(path, probs)
    if st is None:
        return None
    fmt = fmt or ("parquet" if path.suffix.lower() in (".parquet", ".pq") else
                  "tsv" if path.suffix.lower() in (".tsv", ".tab") else "csv")
    if fmt == "parquet":
        return _read_parquet(path, label, probs)
    try:
        lines = _count_lines(path, LIMITS.rows + 1)
        if lines > LIMITS.rows + 1:
            probs.add(f"has more than {LIMITS.rows} rows; larger tables are not read "
                      "(split it into several files or profiles)", file=label)
            return None
        reader = _read_csv_small if st.st_size <= SMALL_CSV_BYTES else _read_csv_large
        return reader(path, label, probs, _DIALECTS[fmt])
    except OSError as exc:
        probs.add(f"cannot be read ({safe(exc.strerror or exc)})", file=label)
        return None


def from_frame(frame, label: str, probs) -> RawTable | None:
    """A pandas DataFrame (or a dict of 1-D arrays) given from Python, as a :class:`RawTable`."""
    if isinstance(frame, dict):
        names = [str(k).strip() for k in frame]
        arrays = [np.asarray(v) for v in frame.values()]
    elif hasattr(frame, "columns") and hasattr(frame, "iloc"):
        names = [str(c).strip() for c in frame.columns]
        arrays = [frame.iloc[:, j].to_numpy() for j in range(len(names))]
    else:
        probs.add(f"must be a pandas DataFrame, a dict of columns or a path, got "
                  f"{safe(type(frame).__name__)}", file=label)
        return None
    if not _check_header(names, label, probs):
        return None
    sizes = {a.shape for a in arrays}
    if any(a.ndim != 1 for a in arrays) or len({s[0] for s in sizes if s}) > 1:
        probs.add("columns must be 1-D and of one length", file=label)
        return None
    n = len(arrays[0]) if arrays else 0
    if n > LIMITS.rows:
        probs.add(f"has {n} rows; at most {LIMITS.rows} are read", file=label)
        return None
    cols = {name: (a if a.dtype.kind in "fiub" else np.asarray(a, dtype=object))
            for name, a in zip(names, arrays)}
    return RawTable(label, names, cols, n)


#: a number as tables write it: ASCII digits, one optional sign, point and exponent (no '_'
#: digit separators, no full-width or other non-ASCII digits, which Python's float() accepts)
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?", re.ASCII)

_MISSING = frozenset({"", "nan", "na", "n/a", "null", "none", "inf", "+inf", "-inf", "infinity",
                      "-infinity", "+infinity"})


def to_float(col: np.ndarray):
    """``(values, bad, missing)``: float values, the mask of entries that are not numbers, and
    the mask of missing, NaN or infinite entries."""
    if col.dtype.kind == "b":
        vals = col.astype(float)
        return vals, np.zeros(len(col), bool), np.zeros(len(col), bool)
    if col.dtype.kind in "fiu":
        vals = col.astype(float)
        return vals, np.zeros(len(col), bool), ~np.isfinite(vals)
    vals = np.full(len(col), np.nan)
    bad = np.zeros(len(col), bool)
    missing = np.zeros(len(col), bool)
    try:  # fast path: every entry converts (and is written as a plain decimal number)
        vals = np.asarray(col, dtype=float)
        if all(isinstance(x, str) and _NUMBER.fullmatch(x.strip()) for x in col):
            missing = ~np.isfinite(vals)
            return vals, bad, missing
        vals = np.full(len(col), np.nan)
    except (ValueError, TypeError):
        pass
    for i, x in enumerate(col):
        s = str(x).strip()
        if s.lower() in _MISSING:
            missing[i] = True
            continue
        if not _NUMBER.fullmatch(s):  # float() also takes '1_000' and non-ASCII digits
            bad[i] = True
            continue
        try:
            v = float(s)
        except ValueError:
            bad[i] = True
            continue
        if math.isfinite(v):
            vals[i] = v
        else:
            missing[i] = True
    return vals, bad, missing
