"""The result of a scene fit (what ``granjax fit`` serialises) and its atomic writing."""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from ._load import as_builtin
from ._schemas import validator

__all__ = ["SceneResult", "write_atomically", "versions"]

FORMAT = "granjax-result/1"


def versions() -> dict:
    import jax
    import jaxlib

    from .. import __version__

    return {"granjax": __version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "numpy": np.__version__, "pandas": pd.__version__, "python": platform.python_version()}


@dataclasses.dataclass
class SceneResult:
    """Outcome of :func:`granjax.fit_scene` / :func:`granjax.simulate_scene`.

    ``values``/``stderr``: best-fit values and one-sigma errors by name; ``parameters`` holds
    them with bounds, ``vary`` and the reason where an error bar is missing; ``derived``
    (e.g. Couette ``sigma``) has propagated errors; ``statistics`` (chi2, dof, redchi, AIC, BIC,
    convergence); ``options`` (requested and chosen fidelity with the reason, xi family, Froude
    convention, error rules); ``batch``: one row per profile of a multi-profile table
    (DataFrame); ``curves``: the data with model values and residuals and the model curves
    (DataFrames, written as CSV). :meth:`to_dict` is exactly ``result.json``.
    """

    scene: str
    scene_file: str | None
    title: str | None
    status: str
    model: str
    parameters: dict
    derived: dict
    correlation: dict | None
    statistics: dict
    options: dict
    tables: dict
    notes: list
    batch: pd.DataFrame | None = None
    curves: dict = dataclasses.field(default_factory=dict)
    versions: dict = dataclasses.field(default_factory=versions)
    created: str = dataclasses.field(
        default_factory=lambda: datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))

    @property
    def values(self) -> dict:
        return {k: p["value"] for k, p in self.parameters.items()}

    @property
    def stderr(self) -> dict:
        return {k: p["stderr"] for k, p in self.parameters.items()}

    def curve_files(self) -> dict:
        return {name: f"{name}.csv" for name in self.curves}

    def to_dict(self) -> dict:
        d = {
            "format": FORMAT, "scene": self.scene, "scene_file": self.scene_file, "title": self.title,
            "status": self.status, "model": self.model, "parameters": self.parameters,
            "derived": self.derived, "correlation": self.correlation, "statistics": self.statistics,
            "options": self.options, "tables": self.tables,
            "batch": None if self.batch is None else self.batch.to_dict("records"),
            "curves": self.curve_files(), "notes": self.notes, "versions": self.versions,
            "created": self.created,
        }
        d = as_builtin(d)
        errors = sorted(validator("result").iter_errors(d), key=lambda e: list(map(str, e.path)))
        if errors:  # a bug, not a user error
            raise RuntimeError("result does not match result.json schema: " + "; ".join(e.message for e in errors[:5]))
        return d

    def to_json(self, indent=2) -> str:
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False) + "\n"

    def report(self) -> str:
        lines = [f"{self.scene} scene {self.scene_file or ''} ({self.status}): {self.model}".rstrip()]
        if self.options.get("fidelity"):
            lines.append(f"  fidelity: {self.options['fidelity']} ({self.options.get('fidelity_reason')})")
        for k, p in self.parameters.items():
            err = p.get("stderr")
            tag = "" if p.get("vary", True) else "  (fixed)"
            reason = p.get("stderr_reason") or ""
            es = f"{err:.4g}" if isinstance(err, float) and np.isfinite(err) else "n/a"
            lines.append(f"  {k:>12} = {p['value']:.6g} +/- {es}{tag}{'  [' + reason + ']' if reason else ''}")
        for k, p in self.derived.items():
            err = p.get("stderr")
            es = f"{err:.4g}" if isinstance(err, float) and np.isfinite(err) else "n/a"
            val = p["value"]
            vs = f"{val:.6g}" if isinstance(val, float) else str(val)
            lines.append(f"  {k:>12} = {vs} +/- {es}  (derived)")
        st = self.statistics
        if st.get("chi2") is not None:
            lines.append(f"  chi2 = {st['chi2']:.4g}, dof = {st['dof']}, redchi = {st['redchi']:.4g}, "
                         f"AIC = {st['aic']:.4g}, BIC = {st['bic']:.4g}, converged = {st['converged']}")
        if self.batch is not None:
            lines.append(f"  {len(self.batch)} profiles:")
            with pd.option_context("display.width", 140, "display.max_columns", 20):
                cols = [c for c in self.batch.columns if c in ("profile_id", "theta_deg", "h", "amplitude",
                                                               "amplitude_err", "xi", "xi_err", "v_slip",
                                                               "v_slip_err", "redchi")]
                lines += ["    " + x for x in self.batch[cols].to_string(index=False,
                                                                       float_format=lambda v: f"{v:.4g}").splitlines()]
        for n in self.notes:
            lines.append(f"  note: {n}")
        return "\n".join(lines)

    def __repr__(self) -> str:  # pragma: no cover - display
        return self.report()

    def write(self, out_dir, *, plots=True) -> Path:
        """Write result.json, the CSV curves and (if granjax.plot exists) PNGs, atomically."""

        def fill(tmp: Path):
            (tmp / "result.json").write_text(self.to_json(), encoding="utf-8")
            for name, df in self.curves.items():
                df.to_csv(tmp / f"{name}.csv", index=False)
            if self.batch is not None:
                self.batch.to_csv(tmp / "profiles.csv", index=False)
            if plots:
                write_plots(self, tmp)

        return write_atomically(out_dir, fill)


def write_plots(result, folder: Path) -> list:
    """Plot hook: ``granjax.plot.write_scene_plots(result, folder) -> list of PNG paths``, if present."""
    try:
        from .. import plot  # type: ignore[attr-defined]
    except ImportError:
        return []
    fn = getattr(plot, "write_scene_plots", None) or getattr(plot, "scene_plots", None)
    if fn is None:
        return []
    import warnings

    try:
        return list(fn(result, Path(folder)) or [])
    except Exception as exc:  # noqa: BLE001 - plots are extras: never lose a fit over a figure
        warnings.warn(f"granjax: plots not written ({type(exc).__name__}: {exc})", stacklevel=2)
        return []


def write_atomically(out_dir, fill) -> Path:
    """Create ``out_dir`` with the files ``fill(tmp_dir)`` writes, all or nothing.

    The files are written into a fresh temporary folder beside ``out_dir``; only when ``fill``
    returns is that folder renamed into place (an existing ``out_dir`` is moved aside first and
    deleted afterwards). On any error nothing is left behind.
    """
    out = Path(out_dir).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    old = None
    try:
        fill(tmp)
        os.chmod(tmp, 0o755)
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.rmdir(old)
            os.replace(out, old)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and old.exists() and not out.exists():
            os.replace(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return out
