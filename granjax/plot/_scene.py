r"""``write_scene_plots``: the PNGs the CLI writes next to ``result.json``.

What the hook reads (the scene result's shape is duck-typed, so it works with the scene
engine's result object and with a ``result.json`` dict alike):

* the scene kind: ``kind=`` or ``result.kind`` / ``result.scene`` (a string, or an object with
  ``.kind``) / ``result["scene"]``;
* the data and model tables: ``frames=`` or ``result.curves`` / ``result.tables`` /
  ``result.frames`` (``{name: DataFrame}``), or for a ``result.json`` dict its ``curves``
  entry ``{name: file}`` with CSV files relative to ``out_dir``;
* the fit: ``fit=`` or ``result.fit`` / the result itself (anything
  :func:`granjax.plot.fit_parts` reads); ``family=`` or the result's ``options["family"]``
  (incline), else inferred from the parameter names.

Couette tables (as produced by the scene engine's ``curves``): ``velocity`` (n, v,
v_err_used, v_model), ``density`` (n, rho, rho_err_used, rho_model), ``model`` (n, v_model,
v_one_sided, v_symmetric, v_coupled, rho_model). Incline tables: ``flows`` (theta_deg, h, u,
u_err), ``h_stop`` (theta_deg, h_stop, h_stop_err), ``profile`` (z, v, h[, profile_id]).
Missing tables or columns skip the figure that needs them.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from .. import incline
from ._couette import couette_density, couette_regime, couette_velocity
from ._diagnostics import correlation_matrix
from ._fitparts import fit_parts
from ._incline import incline_collapse, incline_h_stop, incline_profile

__all__ = ["write_scene_plots"]

DPI = 110


def _get(obj, *keys, default=None):
    for k in keys:
        if isinstance(obj, dict) and k in obj:
            return obj[k]
        if not isinstance(obj, dict) and getattr(obj, k, None) is not None:
            return getattr(obj, k)
    return default


def _kind(result, kind):
    k = kind or _get(result, "kind", "scene")
    k = getattr(k, "kind", k)
    if k not in ("couette", "incline"):
        raise ValueError(f"write_scene_plots: unknown scene kind {k!r} (need 'couette' or 'incline')")
    return k


def _frames(result, frames, out_dir):
    if frames is not None:
        return dict(frames)
    got = _get(result, "curves", "tables", "frames", default={}) or {}
    out = {}
    for name, f in dict(got).items():
        if isinstance(f, pd.DataFrame):
            out[name] = f
        elif isinstance(f, (str, Path)) and Path(out_dir, f).suffix == ".csv" and Path(out_dir, f).exists():
            out[name] = pd.read_csv(Path(out_dir, f))
        elif hasattr(f, "df") and isinstance(f.df, pd.DataFrame):  # a scene Table
            out[name] = f.df
    return out


def _col(df, *names):
    for n in names:
        if df is not None and n in df.columns:
            return df[n].to_numpy(float)
    return None


def _save(fig, path, written):
    fig.savefig(path, dpi=DPI)
    written.append(Path(path))


MAX_BATCH_FIGURES = 6


def _safe_name(pid) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(pid))[:40]


def _couette(fr, fit, out, written, opts, suffix=""):
    vel, den, mod = fr.get("velocity"), fr.get("density"), fr.get("model")
    multi = [df for df in (vel, den) if df is not None and "profile_id" in df.columns]
    if multi:  # a batch: one set of figures per profile, for the first few
        ids = list(dict.fromkeys(pd.concat([df["profile_id"] for df in multi]).astype(str)))
        for pid in ids[:MAX_BATCH_FIGURES]:
            sub = {k: (df[df["profile_id"].astype(str) == pid].drop(columns="profile_id")
                       if "profile_id" in df.columns else df)
                   for k, df in fr.items() if df is not None}
            _couette(sub, None, out, written, opts, suffix=f"_{_safe_name(pid)}")
        return
    values, free, cov = fit_parts(fit) if fit is not None else ({}, [], None)
    sd = {k: float(np.sqrt(cov[i, i])) for i, k in enumerate(free)} if cov is not None and len(free) else {}
    fidelity = _get(opts, "fidelity", default=None)
    if vel is not None:
        model = None
        if mod is not None:
            cols = [c for c in ("v_one_sided", "v_symmetric", "v_coupled") if c in mod]
            first = (f"v_{fidelity}" if fidelity and f"v_{fidelity}" in mod
                     else "v_model" if "v_model" in mod else (cols[0] if cols else None))
            n_m = mod["n"].to_numpy(float)
            model = {}
            if first is not None:
                model["fit" if first == "v_model" else f"fit ({first[2:].replace('_', '-')})"] = (
                    n_m, mod[first].to_numpy(float))
            for c in cols:
                if c != first:
                    model[c[2:].replace("_", "-")] = (n_m, mod[c].to_numpy(float))
            model = model or None
        fig = couette_velocity(_col(vel, "n"), _col(vel, "v"), v_err=_col(vel, "v_err_used", "v_err"),
                               model=model)
        _save(fig, out / f"couette_velocity{suffix}.png", written)
        fig = couette_regime(_col(vel, "n"), _col(vel, "v"), lam=values.get("lam"),
                             lam_star=values.get("lam_star"), log_v0=values.get("log_v0"))
        _save(fig, out / f"couette_regime{suffix}.png", written)
    if den is not None:
        model = None
        if mod is not None and "rho_model" in mod:
            model = (mod["n"].to_numpy(float), mod["rho_model"].to_numpy(float))
        fig = couette_density(_col(den, "n"), _col(den, "rho"), rho_err=_col(den, "rho_err_used", "rho_err"),
                              model=model, rho_cp=values.get("rho_cp"), lam=values.get("lam"),
                              lam_err=sd.get("lam"), shared=vel is not None)
        _save(fig, out / f"couette_density{suffix}.png", written)


def _family_of(values, opts, family):
    fam = family or _get(opts, "family", default=None)
    if fam:
        return fam
    for name, names in incline.FAMILY_PARAMETERS.items():
        if set(names) <= set(values):
            return name
    return None


def _incline(fr, fit, out, written, opts, family):
    values = fit_parts(fit)[0] if fit is not None else {}
    fam = _family_of(values, opts, family)
    flows = fr.get("flows", fr.get("flow"))
    hs = fr.get("h_stop")
    prof = fr.get("profile", fr.get("profiles"))
    g = float(_get(opts, "g", default=1.0))
    conv = _get(opts, "froude", "convention", default="gh")
    if flows is not None and fam is not None:
        th = np.radians(_col(flows, "theta_deg"))
        fig = incline_collapse(th, _col(flows, "h"), _col(flows, "u"), family=fam, params=values,
                               beta=values.get("beta"), g=g, convention=conv,
                               u_err=_col(flows, "u_err"))
        _save(fig, out / "incline_collapse.png", written)
    if fam is not None and (flows is not None or hs is not None):
        data = None
        if hs is not None:
            data = (np.radians(_col(hs, "theta_deg")), _col(hs, "h_stop"), _col(hs, "h_stop_err"))
        kw = {}
        if flows is not None:
            u = _col(flows, "u")
            th = np.radians(_col(flows, "theta_deg"))
            kw = {"flowing": (th[u > 0], _col(flows, "h")[u > 0]),
                  "stopped": (th[~(u > 0)], _col(flows, "h")[~(u > 0)]) if (~(u > 0)).any() else None}
        fig = incline_h_stop(fit, family=fam, data=data, **kw)
        _save(fig, out / "incline_h_stop.png", written)
    if prof is not None and _col(prof, "z") is not None:
        from ._common import new_figure

        fig, ax = new_figure()
        ids = prof["profile_id"] if "profile_id" in prof else pd.Series(["all"] * len(prof))
        for pid in list(dict.fromkeys(ids))[:8]:
            sub = prof[ids.to_numpy() == pid]
            incline_profile(_col(sub, "z"), _col(sub, "v"), h=float(_col(sub, "h")[0]),
                            v_err=_col(sub, "v_err"), label=str(pid), ax=ax)
        _save(fig, out / "incline_profile.png", written)


def write_scene_plots(result, out_dir, *, kind=None, frames=None, fit=None, family=None) -> list[Path]:
    """Write the figures of a fitted scene as PNG files in ``out_dir``; return their paths.

    Couette: ``couette_velocity.png`` (log profile, fit, residuals), ``couette_regime.png``
    (exponential/Gaussian diagnostic), ``couette_density.png``; for a multi-profile table the
    same per profile (``couette_velocity_<profile_id>.png``, ...) for the first
    ``MAX_BATCH_FIGURES`` profiles. Incline:
    ``incline_collapse.png``, ``incline_h_stop.png`` (with 1-sigma band), ``incline_profile.png``.
    Both: ``correlation.png``. See the module docstring for what ``result`` may be. A figure
    that cannot be drawn is skipped with a warning (the fit results are never lost to a plot).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    k = _kind(result, kind)
    fr = _frames(result, frames, out)
    if fit is None:
        fit = _get(result, "fit", default=None)
        if fit is None and _get(result, "values", "parameters") is not None:
            fit = result
    opts = _get(result, "options", default={}) or {}
    written: list[Path] = []
    try:
        if k == "couette":
            _couette(fr, fit, out, written, opts)
        else:
            _incline(fr, fit, out, written, opts, family)
    except Exception as exc:  # noqa: BLE001 - a plot must never cost the user the fit
        warnings.warn(f"write_scene_plots: a {k} figure could not be drawn: {exc!r}", stacklevel=2)
    if fit is not None:
        try:
            _, free, _ = fit_parts(fit)
            if len(free) >= 2:
                _save(correlation_matrix(fit), out / "correlation.png", written)
        except Exception as exc:  # noqa: BLE001
            warnings.warn(f"write_scene_plots: correlation figure skipped: {exc!r}", stacklevel=2)
    return written
