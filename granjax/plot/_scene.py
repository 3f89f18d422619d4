r"""``write_scene_plots``: the figures the CLI writes next to ``result.json``, each with its data.

Every figure is first built as a :class:`FigureData`: panels (axes labels with units, scales) and
series (points with error bars, lines, 1-sigma bands), and only then drawn. The same object is
written as ``<stem>.csv`` in long form, columns ``panel, series, x, y, y_err`` (``y_err`` empty
where there is none; for a band it is the half-width): exactly what is plotted, the source data
journals ask for, and what the tests read back.

Figures (Couette): ``couette_velocity`` (log profile with error bars, fitted model with its band,
residuals), ``couette_regime`` (ln v against n and n^2, or the distance y and y^2 in the scene's
length unit, the fitted fidelity's model),
``couette_density``; a batch draws them for the first profiles and ``profiles_summary`` (every
parameter against the profile, with error bars). Incline: ``incline_collapse`` (every table on
the master curve Fr against h/h_stop, with the flow rule and its band), ``incline_h_stop``
(h_stop(theta) with its band, data, runs, h_start), ``incline_profile`` (v(z) with the model's
band), ``incline_xi`` (xi(tan theta) per angle against the family's law). Both:
``correlation``.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np

from ..scene import _columns as C

__all__ = ["FigureData", "Panel", "Series", "scene_figures", "write_scene_plots", "render"]

DPI = 110
MAX_BATCH_FIGURES = 6
MAX_PROFILES_DRAWN = 8


@dataclasses.dataclass
class Series:
    panel: str
    name: str
    x: np.ndarray
    y: np.ndarray
    y_err: np.ndarray | None = None
    style: str = "points"  # points | open | line | band | dashed
    color: str | None = None


@dataclasses.dataclass
class Panel:
    name: str
    xlabel: str
    ylabel: str
    yscale: str = "linear"
    xscale: str = "linear"
    tan_axis: bool = False
    #: x in a physical length, ``(bead diameter, unit)``: layers n = x / bead diameter on a top axis
    #: (labelled ``layer_label``; ``(bead diameter², unit)`` for an axis of squared distances)
    layer_axis: tuple | None = None
    layer_label: str = "layer n"
    #: y in a physical length: the bead diameter, layers y / bead diameter on a right axis
    layer_y: float | None = None
    #: x tick labels at x = 0, 1, ... (a per-run column of labels or dates, in their text order)
    xticklabels: tuple | None = None
    #: the panel's own title (a batch's profile id)
    title: str = ""
    ylim_data: bool = True  # limits follow the data points, not a model that plunges below them
    ymin_zero: bool = False
    fit_lines: bool = True  # the y range takes in the curves too (not for a diverging h_stop)


@dataclasses.dataclass
class FigureData:
    stem: str
    title: str
    panels: list
    series: list = dataclasses.field(default_factory=list)
    grid: tuple = (1, 1)
    heights: tuple | None = None
    size: tuple = (5.6, 4.2)

    def add(self, *args, **kw):
        self.series.append(Series(*args, **kw))

    def rows(self):
        for s in self.series:
            x = np.asarray(s.x, float)
            y = np.asarray(s.y, float)
            e = None if s.y_err is None else np.asarray(s.y_err, float)
            for i in range(len(x)):
                yield s.panel, s.name, x[i], y[i], (None if e is None else e[i])

    def to_csv(self, path) -> None:
        def cell(v):
            return "" if v is None or not math.isfinite(v) else repr(float(v))

        with open(path, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(["panel", "series", "x", "y", "y_err"])
            for panel, name, x, y, e in self.rows():
                w.writerow([panel, name, cell(x), cell(y), cell(e)])


# --------------------------------------------------------------------------------------------
# drawing


def _new_figure(fd: FigureData):
    from matplotlib.figure import Figure

    fig = Figure(figsize=fd.size, layout="constrained")
    rows, cols = fd.grid
    kw = {"height_ratios": fd.heights} if fd.heights else {}
    axes = fig.subplots(rows, cols, squeeze=False, gridspec_kw=kw)
    for ax in axes.ravel()[len(fd.panels):]:  # a grid larger than the panels: no empty axes
        fig.delaxes(ax)
    return fig, {p.name: ax for p, ax in zip(fd.panels, axes.ravel())}


def render(fd: FigureData):
    """Draw a :class:`FigureData` on a new matplotlib Figure (never registered with pyplot)."""
    from ._common import mark_off_axis

    fig, axes = _new_figure(fd)
    colors = {}
    for i, s in enumerate(fd.series):
        colors.setdefault((s.panel, s.name), s.color or f"C{len([k for k in colors if k[0] == s.panel]) % 10}")
    for p in fd.panels:
        ax = axes[p.name]
        ax.set_yscale(p.yscale)
        ax.set_xscale(p.xscale)
        data_y, line_y = [], []
        for s in (s for s in fd.series if s.panel == p.name):
            col = colors[(s.panel, s.name)]
            x, y = np.asarray(s.x, float), np.asarray(s.y, float)
            e = None if s.y_err is None else np.nan_to_num(np.asarray(s.y_err, float))
            ok = np.isfinite(x) & np.isfinite(y)
            if p.yscale == "log":
                off = ok & ~(y > 0)
                if off.any() and s.style in ("points", "open"):
                    mark_off_axis(ax, x[off], label=f"{s.name}: {int(off.sum())} at v <= 0 (off the log axis)",
                                  color=col)
                ok &= y > 0
            if not ok.any():
                continue
            if s.style in ("points", "open"):
                mfc = "none" if s.style == "open" else None
                if e is not None:
                    err = e[ok]
                    if p.yscale == "log":
                        err = np.vstack([np.minimum(err, y[ok] * (1 - 1e-3)), err])
                    ax.errorbar(x[ok], y[ok], yerr=err, fmt="o", ms=4.5, capsize=2, color=col, mfc=mfc,
                                elinewidth=0.9, label=s.name, zorder=3)
                else:
                    ax.plot(x[ok], y[ok], "o", ms=5, color=col, mfc=mfc, label=s.name, zorder=3)
                data_y.append(y[ok] + (0 if e is None else e[ok]))
                data_y.append(y[ok] - (0 if e is None else e[ok]))
            elif s.style == "band":
                ax.plot(x[ok], y[ok], "-", color=col, lw=1.6, label=s.name, zorder=2)
                if e is not None:
                    lo, hi = y[ok] - e[ok], y[ok] + e[ok]
                    if p.yscale == "log":
                        lo = np.where(lo > 0, lo, y[ok] * 1e-3)
                    ax.fill_between(x[ok], lo, hi, color=col, alpha=0.35, lw=0.6, edgecolor=col,
                                    label=f"{s.name}: ±1σ")
                line_y.append((x[ok], y[ok]))
            else:
                ax.plot(x[ok], y[ok], "--" if s.style == "dashed" else "-", color=col, lw=1.3, label=s.name,
                        zorder=2)
        ax.set_xlabel(p.xlabel)
        ax.set_ylabel(p.ylabel)
        if p.xticklabels is not None:
            ax.set_xticks(np.arange(len(p.xticklabels)), list(p.xticklabels), rotation=30, ha="right",
                          fontsize="x-small")
        if p.ylim_data and data_y:
            _limits(ax, p, data_y, line_y)
        elif p.ymin_zero:
            ax.set_ylim(bottom=0)
        if p.tan_axis:
            sec = ax.secondary_xaxis("top", functions=(lambda d: np.tan(np.radians(d)),
                                                       lambda t: np.degrees(np.arctan(t))))
            sec.set_xlabel("tan θ", fontsize="small")
        if p.layer_axis is not None:
            bd = p.layer_axis[0]
            sec = ax.secondary_xaxis("top", functions=(lambda y, bd=bd: y / bd, lambda n, bd=bd: n * bd))
            sec.set_xlabel(p.layer_label, fontsize="small")
        if p.layer_y is not None:
            bd = p.layer_y
            sec = ax.secondary_yaxis("right", functions=(lambda y, bd=bd: y / bd, lambda n, bd=bd: n * bd))
            sec.set_ylabel("layers", fontsize="small")
        if p.title:
            ax.set_title(p.title, fontsize="small")
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize="x-small", loc="best")
    if fd.title:
        import textwrap

        fig.suptitle("\n".join(textwrap.wrap(fd.title, 70)), fontsize="small")
    return fig


def _limits(ax, p, data_y, line_y):
    """y limits from the data points with their error bars (and, from 0, the curves over the data's
    x range), so that a model plunging decades below the data does not squash them."""
    ys = np.concatenate(data_y)
    ys = ys[np.isfinite(ys)]
    if p.yscale == "log":
        ys = ys[ys > 0]
        if ys.size:
            ax.set_ylim(ys.min() / 3, ys.max() * 3)
        return
    if not ys.size:
        return
    lo, hi = float(ys.min()), float(ys.max())
    if p.ymin_zero:
        lo = 0.0
        for x, y in (line_y if p.fit_lines else ()):
            fin = y[np.isfinite(y)]
            if fin.size:
                hi = max(hi, min(float(fin.max()), 3 * hi if hi > 0 else float(fin.max())))
    span = hi - lo if hi > lo else max(abs(hi), 1e-12)
    ax.set_ylim(lo if p.ymin_zero else lo - 0.1 * span, hi + 0.25 * span)


# --------------------------------------------------------------------------------------------
# Couette figures


def _vunit(result) -> str:
    u = result.options.get("units", {}).get("velocity")
    return "" if u in (None, "", "arbitrary") else u


def _stopped(result) -> list:
    flow = result.tables.get("flow")
    return list(flow.stopped_runs or ()) if flow is not None else []


def _with_unit(name, unit):
    return f"{name} ({unit})" if unit else f"{name} (arbitrary units)"


def _position(result):
    """``(x of layers n, label, layer_axis)``: distances in the scene's length unit with the
    layers on a top axis where it has one, else the layers themselves."""
    from ..scene._build import length_of

    length = length_of(result.options.get("units", {}))
    if length is None:
        return (lambda n: np.asarray(n, float)), "layer n (from the moving wall)", None
    bd, unit = length
    return (lambda n: np.asarray(n, float) * bd), f"distance from the moving wall ({unit})", length


def _couette_figures(result, frames, suffix="", label=""):
    out = []
    vel, den, mod = frames.get("velocity"), frames.get("density"), frames.get("model")
    vunit = _vunit(result)
    fid = result.options.get("fidelity")
    title = f"{result.title or 'Couette'}{label}"
    at, layer, layers = _position(result)
    if vel is not None:
        fd = FigureData("couette_velocity" + suffix, title,
                        [Panel("velocity", "", _with_unit("velocity v", vunit), yscale="log", layer_axis=layers),
                         Panel("residual", layer, "(v − model)/σ", ylim_data=False)],
                        grid=(2, 1), heights=(3, 1.2), size=(5.8, 5.0))
        fd.add("velocity", "data", at(vel[C.N]), vel[C.V], vel[C.V_ERR_USED])
        if mod is not None and C.V_MODEL in mod:
            fd.add("velocity", f"model ({fid})", at(mod[C.N]), mod[C.V_MODEL], mod[C.V_MODEL_ERR], "band", "C1")
        fd.add("residual", "residual", at(vel[C.N]), vel[C.RESIDUAL])
        fd.add("residual", "zero", at([float(np.min(vel[C.N])), float(np.max(vel[C.N]))]), [0.0, 0.0],
               style="dashed", color="0.4")
        out.append(fd)
        pos = vel[C.V] > 0
        if layers is None:
            xlabels, tops = ("n (layers)", "n² (layers²)"), (None, None)
        else:
            bd, unit = layers
            xlabels = (f"distance y from the moving wall ({unit})", f"y² ({unit}²)")
            tops = ((bd, unit), (bd * bd, unit + "²"))
        ylabel = f"ln v   (v in {vunit})" if vunit else "ln v"
        fd = FigureData("couette_regime" + suffix, title + ": exponential or Gaussian?",
                        [Panel("ln v against n", xlabels[0], ylabel, layer_axis=tops[0]),
                         Panel("ln v against n^2", xlabels[1], ylabel, layer_axis=tops[1], layer_label="layer n²")],
                        grid=(1, 2), size=(9.0, 3.8))
        for panel, power in (("ln v against n", 1), ("ln v against n^2", 2)):
            fd.add(panel, "data (v > 0)", at(vel[C.N][pos]) ** power, np.log(vel[C.V][pos]))
            if mod is not None and C.V_MODEL in mod:
                ok = mod[C.V_MODEL] > 0
                n = mod[C.N][ok]
                fd.add(panel, f"model ({fid})", at(n) ** power, np.log(mod[C.V_MODEL][ok]), style="line", color="C1")
            if pos.sum() >= 2:
                x = at(vel[C.N][pos]) ** power
                coef = np.polyfit(x, np.log(vel[C.V][pos]), 1)
                g = np.linspace(0, x.max(), 50)
                fd.add(panel, "straight line", g, np.polyval(coef, g), style="dashed", color="C3")
        out.append(fd)
    prof = frames.get("shared_lambda_profile")
    test = (result.tests or {}).get("shared_lambda")
    if prof is not None and test is not None:
        lv = float(prof["lam_v"][0])
        lr, m2 = np.asarray(prof["lam_rho"], float), np.asarray(prof["delta_m2lnL"], float)
        at_lv = np.isclose(lr, lv, rtol=1e-12, atol=0.0)
        grid = ~at_lv
        # the grid spans lam_rho +/- 4 sigma; lam_v may lie decades away: a log axis, and the
        # value at lam_rho = lam_v as a point of its own (no line drawn across the gap)
        far = grid.any() and (lv > 3 * lr[grid].max() or lv < lr[grid].min() / 3)
        fd = FigureData("couette_shared_lambda" + suffix, title + ": one lambda for velocity and density?",
                        [Panel("profile likelihood", "λ_ρ (layers), λ_v held at its separate fit",
                               "−2 Δln L (profile)", ylim_data=False, ymin_zero=True,
                               xscale="log" if far and lr.min() > 0 else "linear")])
        if far:
            fd.add("profile likelihood", "profile of λ_ρ", lr[grid], m2[grid], style="line", color="C0")
            fd.add("profile likelihood", "at λ_ρ = λ_v", lr[at_lv], m2[at_lv], style="points", color="C3")
        else:
            fd.add("profile likelihood", "profile of λ_ρ", lr, m2, style="line", color="C0")
        top = float(np.nanmax(prof["delta_m2lnL"])) if len(prof) else 1.0
        fd.add("profile likelihood", f"shared hypothesis λ_ρ = λ_v = {lv:.3g}", [lv, lv], [0.0, max(top, 4.0)],
               style="dashed", color="C3")
        for level, name in ((1.0, "1σ (Δ = 1)"), (3.84, "95 % (Δ = 3.84)")):
            fd.add("profile likelihood", name, [float(np.min(prof["lam_rho"])), float(np.max(prof["lam_rho"]))],
                   [level, level], style="dashed", color="0.5")
        fd.title += f" p = {test['p_value']:.3g} ({test['method']})"
        out.append(fd)
    if den is not None:
        fd = FigureData("couette_density" + suffix, title,
                        [Panel("density", layer, "density ρ (solid fraction or data units)", layer_axis=layers)])
        fd.add("density", "data", at(den[C.N]), den[C.RHO], den[C.RHO_ERR_USED])
        if mod is not None and C.RHO_MODEL in mod:
            fd.add("density", "model ρ_cp (1 − a e^(−n/λ))", at(mod[C.N]), mod[C.RHO_MODEL], mod[C.RHO_MODEL_ERR],
                   "band", "C1")
        out.append(fd)
    return out


def _couette_examples(result, frames):
    """A batch's first :data:`MAX_BATCH_FIGURES` profiles, one panel each: data, the fitted
    model with its 1-sigma band (one figure: a PNG per profile cost half a second each)."""
    ids = list(result.profiles[C.PROFILE_ID])[:MAX_BATCH_FIGURES]
    fids = dict(zip(result.profiles[C.PROFILE_ID], result.profiles["fidelity"])) \
        if "fidelity" in result.profiles.names else {}
    vunit = _vunit(result)
    cols = min(3, len(ids))
    rows = -(-len(ids) // cols)
    n_all = len(result.profiles)
    title = (f"{result.title or 'Couette'}: the first {len(ids)} of {n_all} profiles"
             if n_all > len(ids) else f"{result.title or 'Couette'}: {n_all} profiles")
    at, layer, _ = _position(result)
    fd = FigureData("couette_profiles", title,
                    [Panel(f"profile {pid}", layer, _with_unit("velocity v", vunit), yscale="log", title=str(pid))
                     for pid in ids],
                    grid=(rows, cols), size=(3.4 * cols + 0.4, 2.9 * rows + 0.6))
    for pid in ids:
        part = _split(frames, pid)
        vel, mod = part.get("velocity"), part.get("model")
        panel = f"profile {pid}"
        fd.add(panel, "data", at(vel[C.N]), vel[C.V], vel[C.V_ERR_USED])
        if mod is not None and C.V_MODEL in mod:
            fd.add(panel, f"model ({fids.get(pid, result.options.get('fidelity'))})", at(mod[C.N]),
                   mod[C.V_MODEL], mod[C.V_MODEL_ERR], "band", "C1")
    return fd


def _split(frames, pid):
    return {k: _select(f, f[C.PROFILE_ID] == pid) for k, f in frames.items() if C.PROFILE_ID in f}


def _select(frame, mask):
    from ..scene._result import Frame

    return Frame({k: v[mask] for k, v in frame.columns.items()})


def _summary(result):
    """Each profile's parameters with their error bars against the scene's ``plot.x`` (a per-run
    column of the data, passed through to profiles.csv), else against the profiles in
    profile_id order (the first ids in the x label)."""
    prof = result.profiles
    names = [c for c in prof.names if c + "_err" in prof.names and c not in ("v0", "s")
             and not (c.endswith("_length") and c[:-len("_length")] in prof.names)]
    names = names[:6]
    rows = len(names)
    x_name = result.options.get("plot_x")
    x = _numbers(prof[x_name]) if x_name is not None and x_name in prof.names else None
    ticks = None
    if x is not None:
        xlabel = x_name
    elif x_name is not None and x_name in prof.names:
        # one label per profile that is not a number (a date, a run label): the profiles in the
        # labels' text order (ISO dates in time order), each label at its tick
        labels = sorted({str(v) for v in prof[x_name]})
        ticks = tuple(labels)
        x = np.asarray([labels.index(str(v)) for v in prof[x_name]], float)
        xlabel = f"{x_name} (in its text order)"
    else:
        x = np.arange(len(prof), dtype=float)
        ids = [str(i) for i in prof["profile_id"]]
        xlabel = "profile, in profile_id order (" + ", ".join(ids[:3]) + (", ..." if len(ids) > 3 else "") + ")"
        if x_name is not None:
            xlabel += f"; plot.x = {x_name!r} is not one number per profile"
    axes = {n: _axis(result, n) for n in names}
    fd = FigureData("profiles_summary", f"{result.title or result.scene}: {len(prof)} profiles",
                    [Panel(n, xlabel, axes[n][0], ylim_data=False, layer_y=axes[n][1], xticklabels=ticks)
                     for n in names],
                    grid=(rows, 1), size=(6.0, 1.9 * rows + 0.6))
    for n in names:
        # a length in the scene's unit where profiles.csv has it (lam_length), layers on the right
        col = n + "_length" if axes[n][1] is not None and n + "_length" in prof.names else n
        fd.add(n, n, x, prof[col], prof[col + "_err"])
    return fd


def _numbers(values):
    """``values`` as floats, or None where any is not a finite number."""
    try:
        out = np.asarray([float(v) for v in values], float)
    except (TypeError, ValueError):
        return None
    return out if np.isfinite(out).all() else None


def _axis(result, name, unit=None) -> tuple:
    """``(label, bead diameter or None)`` of the axis of a parameter or a profiles.csv column in
    ``unit`` (None: "layers" for a Couette length, else none): a length in layers is drawn in the
    scene's length unit where it has one (its value times the bead diameter, returned for a
    secondary axis in layers), else in layers; ``log_v0`` as the ln of a velocity in the scene's
    velocity unit."""
    from ..scene._build import length_of

    if unit is None:
        couette_length = name in ("lam", "lam_star", "lam_v", "lam_rho") or name.startswith("depth_")
        unit = "layers" if result.scene == "couette" and couette_length else ""
    if unit == "layers":
        length = length_of(result.options.get("units", {}))
        return (f"{name} ({length[1]})", length[0]) if length is not None else (f"{name} (layers)", None)
    if name == "log_v0" and _vunit(result):
        return f"{name} (ln of v0 in {_vunit(result)})", None
    return (f"{name} ({unit})" if unit else name), None


# --------------------------------------------------------------------------------------------
# incline figures


def _incline_figures(result, fr):
    out = []
    units = result.options.get("units", {})
    L = units.get("length", "d")
    V = units.get("velocity", "")
    title = result.title or "incline"
    conv = result.options.get("froude", "gh")
    fr_label = "Froude number u/√(g h)" if conv == "gh" else "Froude number u/√(g h cos θ)"
    flow, hst, hsa, prof, model = (fr.get(k) for k in ("flow", "h_stop", "h_start", "profile", "model"))
    profiles = result.profiles
    if (flow is not None or (profiles is not None and C.H_OVER_H_STOP in profiles)) and result.parameters.get("beta"):
        fd = FigureData("incline_collapse", title + ": master curve",
                        [Panel("master curve", "h / h_stop(θ)", fr_label, ymin_zero=True)])
        xmax = 0.0
        if flow is not None:
            from matplotlib.colors import to_hex

            from ._common import angle_colors

            # one colour per angle from a sequential map (the default cycle repeats after 10 angles)
            shade = angle_colors(flow[C.THETA_DEG])
            for th in np.unique(flow[C.THETA_DEG]):
                sel = flow[C.THETA_DEG] == th
                fd.add("master curve", f"flow runs θ = {th:g}°", flow[C.H_OVER_H_STOP][sel], flow[C.FR][sel],
                       flow[C.FR_ERR_USED][sel], color=to_hex(shade[float(np.round(th, 6))]))
            xmax = max(xmax, float(np.nanmax(flow[C.H_OVER_H_STOP][np.isfinite(flow[C.H_OVER_H_STOP])], initial=0)))
            stopped = _stopped(result)
            if stopped:
                fd.add("master curve", "stopped runs (u = 0)", [s["h_over_h_stop"] for s in stopped],
                       [0.0] * len(stopped), style="open", color="0.3")
        if profiles is not None and C.H_OVER_H_STOP in profiles:
            fd.add("master curve", "profiles (depth average)", profiles[C.H_OVER_H_STOP], profiles[C.FR],
                   profiles[C.FR_ERR_USED], color="C3")
            xmax = max(xmax, float(np.nanmax(profiles[C.H_OVER_H_STOP])))
        line = fr.get("master")
        if line is not None:
            fd.add("master curve", "flow rule", line[C.X_GRID], line[C.FR_LINE], line[C.FR_LINE_ERR], "band", "0.2")
        out.append(fd)
    if model is not None and C.H_STOP_MODEL in model:
        fd = FigureData("incline_h_stop", title + ": h_stop(θ)",
                        [Panel("h_stop", "", f"thickness h ({L})", tan_axis=True, ymin_zero=True, fit_lines=False),
                         Panel("relative error", "inclination θ (degrees)", "1σ of the curve (%)",
                               ylim_data=False, ymin_zero=True)],
                        grid=(2, 1), heights=(3, 1.1), size=(5.8, 5.2))
        fd.add("h_stop", "h_stop(θ) fit", model[C.THETA_DEG], model[C.H_STOP_MODEL], model[C.H_STOP_MODEL_ERR],
               "band", "C1")
        with np.errstate(invalid="ignore", divide="ignore"):
            rel = 100 * model[C.H_STOP_MODEL_ERR] / model[C.H_STOP_MODEL]
        ok = np.isfinite(rel) & (rel < 100) & np.isfinite(model[C.H_STOP_MODEL]) & (model[C.H_STOP_MODEL] > 0)
        fd.add("relative error", "h_stop(θ)", model[C.THETA_DEG][ok], rel[ok], style="line", color="C1")
        if C.H_START_MODEL in model:
            fd.add("h_stop", "h_start(θ) fit", model[C.THETA_DEG], model[C.H_START_MODEL],
                   model[C.H_START_MODEL_ERR], "band", "C3")
            with np.errstate(invalid="ignore", divide="ignore"):
                rel = 100 * model[C.H_START_MODEL_ERR] / model[C.H_START_MODEL]
            ok = np.isfinite(rel) & (rel < 100) & np.isfinite(model[C.H_START_MODEL]) & (model[C.H_START_MODEL] > 0)
            fd.add("relative error", "h_start(θ)", model[C.THETA_DEG][ok], rel[ok], style="line", color="C3")
        if hst is not None:
            fd.add("h_stop", "h_stop data", hst[C.THETA_DEG], hst[C.H_STOP], hst[C.H_STOP_ERR_USED], color="C0")
        if hsa is not None:
            fd.add("h_stop", "h_start data", hsa[C.THETA_DEG], hsa[C.H_START], hsa[C.H_START_ERR_USED], color="C5")
        if flow is not None:
            fd.add("h_stop", "runs that kept flowing", flow[C.THETA_DEG], flow[C.H], color="C2")
        stopped = _stopped(result)
        if stopped:
            fd.add("h_stop", "runs that stopped", [s["theta_deg"] for s in stopped], [s["h"] for s in stopped],
                   style="open", color="C3")
        out.append(fd)
    if prof is not None:
        pm = fr.get("profile_model")
        fd = FigureData("incline_profile", title + ": velocity profiles",
                        [Panel("profiles", f"height above the base z ({L})", f"velocity v ({V})", ylim_data=False)])
        for pid in list(dict.fromkeys(prof[C.PROFILE_ID].tolist()))[:MAX_PROFILES_DRAWN]:
            sel = prof[C.PROFILE_ID] == pid
            name = str(pid) if pid != "all" else "data"
            fd.add("profiles", name, prof[C.Z][sel], prof[C.V][sel], prof[C.V_ERR_USED][sel])
            if pm is not None:
                s2 = pm[C.PROFILE_ID] == pid
                fd.add("profiles", f"{name}: model", pm[C.Z][s2], pm[C.V_MODEL][s2], pm[C.V_MODEL_ERR][s2], "band")
        out.append(fd)
    xi = fr.get("xi_by_angle")
    if xi is not None and len(xi):
        fd = FigureData("incline_xi", title + ": coherence length ξ(tan θ)",
                        [Panel("xi", "tan θ", f"ξ ({L})", ymin_zero=True)])
        fd.add("xi", f"ξ per angle ({result.options.get('profile_xi')})", xi[C.TAN_THETA], xi[C.XI], xi[C.XI_ERR])
        if model is not None and C.XI_LAW in model:
            t = np.tan(np.radians(model[C.THETA_DEG]))
            ok = np.isfinite(model[C.XI_LAW])
            if ok.any():
                top = 3 * float(np.nanmax(xi[C.XI])) if np.isfinite(xi[C.XI]).any() else np.inf
                ok &= model[C.XI_LAW] < top
                fd.add("xi", "family law 0.4 F h_stop/(β √c)", t[ok], model[C.XI_LAW][ok], model[C.XI_LAW + "_err"][ok],
                       "band", "C1")
        out.append(fd)
    return out


def _correlation(result):
    corr = result.correlation
    if not corr or len(corr) < 2:
        return None
    names = list(corr)
    fd = FigureData("correlation", "parameter correlation", [Panel("correlation", "parameter", "correlation")])
    for a in names:
        fd.add("correlation", a, np.arange(len(names), dtype=float),
               [np.nan if corr[a][b] is None else corr[a][b] for b in names])
    fd.names = names
    return fd


def _posterior(result):
    """The corner plot of the posterior draws (the draws file posterior.csv is its data)."""
    d = result.curves.get("posterior")
    if d is None:
        return None
    names = list(dict.fromkeys(d["panel"].tolist()))
    replicas = len((result.extra.get("posterior") or {}).get("temperatures") or [1])
    how = "NUTS" if replicas == 1 else f"NUTS, replica exchange of {replicas}"
    fd = FigureData("posterior", f"{result.title or result.scene}: posterior ({how}) and the least-squares fit",
                    [Panel(n, n, "") for n in names], grid=(len(names), len(names)),
                    size=(2.3 * len(names) + 1.0, 2.3 * len(names) + 0.6))
    for n in names:
        sel = d["panel"] == n
        fd.add(n, "draws", d["x"][sel], d["y"][sel], style="line")
    fd.names = names
    fd.best = {n: result.parameters[n].value for n in names if n in result.parameters}
    # axis labels with the parameters' units; a length in layers in the scene's length unit (the
    # draws times the bead diameter; the diagonal's top axis in layers, posterior.csv's values)
    axes = {n: _axis(result, n, result.parameters[n].unit if n in result.parameters else "") for n in names}
    fd.labels = {n: a[0] for n, a in axes.items()}
    fd.factors = {n: a[1] for n, a in axes.items() if a[1] is not None}
    fd.source = "posterior.csv"  # the draws file written with the result is this figure's data
    return fd


def _render_corner(fd):
    from matplotlib.figure import Figure

    names = fd.names
    k = len(names)
    factors = getattr(fd, "factors", {})
    draws = {n: np.asarray(next(s.y for s in fd.series if s.panel == n), float) * factors.get(n, 1.0)
             for n in names}
    best = {n: v * factors.get(n, 1.0) for n, v in fd.best.items()}
    fig = Figure(figsize=fd.size, layout="constrained")
    axes = fig.subplots(k, k, squeeze=False)
    for i, a in enumerate(names):
        for j, b in enumerate(names):
            ax = axes[i, j]
            if j > i:
                ax.set_visible(False)
                continue
            if i == j:
                ax.hist(draws[a], bins=40, color="C0", alpha=0.8)
                if a in best:
                    ax.axvline(best[a], color="C3", lw=1.2, label="least-squares fit")
                ax.set_yticks([])
                if a in factors:
                    bd = factors[a]
                    sec = ax.secondary_xaxis("top", functions=(lambda y, bd=bd: y / bd, lambda n, bd=bd: n * bd))
                    sec.set_xlabel("layers", fontsize="x-small")
            else:
                step = max(1, len(draws[a]) // 3000)
                ax.plot(draws[b][::step], draws[a][::step], ".", ms=1.5, alpha=0.3, color="C0")
                if a in best and b in best:
                    ax.plot([best[b]], [best[a]], "+", color="C3", ms=10, mew=1.5)
            if i == k - 1:
                ax.set_xlabel(fd.labels.get(b, b))
            if j == 0 and i > 0:
                ax.set_ylabel(fd.labels.get(a, a))
    if k:
        axes[0, 0].legend(fontsize="x-small")
    fig.suptitle(fd.title, fontsize="small")
    return fig


def _render_correlation(fd):
    from ._diagnostics import correlation_matrix

    names = fd.names
    m = np.array([np.asarray(s.y, float) for s in fd.series])
    return correlation_matrix(m, names)


def scene_figures(result) -> list:
    """The :class:`FigureData` of every figure of a scene result."""
    frames = dict(result.curves)
    out = []
    from ..scene._kind import scene_kind

    out += scene_kind(result.scene).figures(result, frames)
    corr = _correlation(result)
    if corr is not None:
        out.append(corr)
    post = _posterior(result)
    if post is not None:
        out.append(post)
    return out


def write_scene_plots(result, out_dir) -> list:
    """Write every figure of a scene result as ``<stem>.png`` with ``<stem>.csv`` beside it
    (long form: panel, series, x, y, y_err); returns the PNG paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    special = {"correlation": _render_correlation, "posterior": _render_corner}
    for fd in scene_figures(result):
        fig = special.get(fd.stem, render)(fd)
        fig.savefig(out / f"{fd.stem}.png", dpi=DPI, metadata={"Software": None})
        if getattr(fd, "source", None) is None:  # else its data file is written with the result
            fd.to_csv(out / f"{fd.stem}.csv")
        written.append(out / f"{fd.stem}.png")
    return written
