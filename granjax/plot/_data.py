"""Locate the bundled example tables in ``fits/`` by their columns (for notebooks and figures)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["find_table", "fits_root"]


def fits_root(start=None) -> Path:
    """The project's ``fits/`` folder: ``$GRANJAX_FITS`` if set, else ``fits/`` in ``start`` or
    the nearest parent of it (default: the working directory) that has one."""
    env = os.environ.get("GRANJAX_FITS")
    if env:
        return Path(env)
    here = Path(start or Path.cwd()).resolve()
    for d in (here, *here.parents):
        if (d / "fits").is_dir():
            return d / "fits"
    raise FileNotFoundError(f"no fits/ folder in {here} or its parents (set GRANJAX_FITS)")


def _header(path: Path) -> list[str]:
    """Column names of a CSV file (the first line that is not a ``#`` comment)."""
    with open(path, encoding="utf-8") as f:
        for line in f:
            if not line.startswith("#"):
                return [c.strip() for c in line.strip().split(",")]
    return []


def find_table(columns, *, prefer=(), root=None, many=False):
    """The CSV file(s) under ``fits/`` whose header has every one of ``columns``.

    ``columns``: names, or tuples of alternatives (``("rho", "solid_fraction")``). ``prefer``:
    substrings of the path that rank a file first (e.g. ``"U0.1"``). Returns the best Path, or
    with ``many=True`` the sorted list. Raises FileNotFoundError naming what was looked for.
    """
    root = Path(root) if root is not None else fits_root()
    want = [(c,) if isinstance(c, str) else tuple(c) for c in columns]
    hits = []
    for p in sorted(root.rglob("*.csv")):
        cols = set(_header(p))
        if all(any(a in cols for a in alts) for alts in want):
            hits.append(p)
    if not hits:
        raise FileNotFoundError(f"no CSV under {root} with columns {want}")
    score = lambda p: (-sum(s in str(p) for s in prefer), str(p))  # noqa: E731
    hits.sort(key=score)
    return hits if many else hits[0]
