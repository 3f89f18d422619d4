"""The plain-text report of a scene result (what ``granjax fit`` prints), lmfit style."""

from __future__ import annotations

import math

from .._status import steps_text
from .._text import safe
from ..fit._stats import aic_convention

__all__ = ["report"]


def _pm(value, err, unit="") -> str:
    if value is None:
        return "n/a"
    u = f" {unit}" if unit else ""
    if err is None or not math.isfinite(err):
        return f"{value:.6g}{u}"
    return f"{value:.6g} +/- {err:.2g}{u}"


def _scaled(r) -> str:
    """What the printed chi2 is where an error scale is estimated: with the scale (s per table),
    beside the raw chi2 (with the errors before it, least_squares' chi-square)."""
    st = r.statistics
    if st.absolute_sigma or st.chi2_raw is None:
        return ""
    scales = {k: t.errors.scale for k, t in (r.tables or {}).items()
              if t.errors is not None and isinstance(t.errors.scale, (int, float))}
    if not scales:  # no table's scale was estimated (a plugin kind's least_squares fit: chi2 is raw)
        return ""
    s = ", ".join(f"{v:.4g}" + (f" ({k})" if len(scales) > 1 else "") for k, v in scales.items())
    return (f" (with the estimated error scale{'s' if len(scales) > 1 else ''} s = {s}"
            f"; raw chi2 = {st.chi2_raw:.6g})")


def _in_length(q) -> str:
    """``"  = value in the scene's length unit"`` of a parameter or quantity given in layers (""
    where it has none, or is in that unit already)."""
    if q.length_unit is None or q.value_length is None or q.length_unit == q.unit:
        return ""
    return f"  = {_pm(q.value_length, q.stderr_length, q.length_unit)}"


def report(r) -> str:
    lines = [f"{r.scene} scene {r.scene_file or ''}: {r.model}".replace("  ", " ")]
    if r.title:
        lines.append(f"  {safe(r.title, 400)}")
    st = r.statistics
    if st is not None:
        verdict = {"converged": "converged", "at_bound": "converged, with a parameter at a bound",
                   "not_converged": "DID NOT CONVERGE", "no_solution": "NO MODEL SOLUTION"}[st.status]
        lines.append(f"  status: {verdict} ({st.message}; {steps_text(st.n_steps, st.max_steps_reached)})")
        if st.chi2 is not None:
            red = f"{st.redchi:.4g}" if st.redchi is not None else "n/a"
            lines.append(f"  chi2 = {st.chi2:.6g}{_scaled(r)}, dof = {st.dof}, chi2/dof = {red}, "
                         f"AIC = {st.aic:.6g}, BIC = {st.bic:.6g}")
            refined = any(t.errors is not None and t.errors.refine for t in (r.tables or {}).values())
            lines.append(f"  ({aic_convention(st.absolute_sigma)}"
                         + ("; plus 2 sum ln sigma of the tables whose weights are refined from the fit)"
                            if refined else ")"))
        if st.gof:
            lines.append(f"  goodness of fit: {st.gof}")
    opts = r.options
    if opts.get("fidelity"):
        lines.append(f"  fidelity: {opts['fidelity']} ({opts.get('fidelity_reason')})")
    spread = opts.get("observable_spread")
    if spread:
        parts = [f"{k} {v['range']:.3g}" + (f" ({v['in_stderr']:.2g} sd)" if v.get("in_stderr") is not None else "")
                 for k, v in spread.items()]
        lines.append("  observables across the fidelities compared (range): " + ", ".join(parts))
    if r.parameters:
        rule = st.intervals.split(", ", 1)[-1] if st is not None and st.intervals else ""
        lines.append("  [[parameters]]" + (f"  (95% intervals: {rule})" if rule else ""))
        w = max(len(k) for k in r.parameters)
        for k, p in r.parameters.items():
            tag = "" if p.vary else "  (fixed)"
            why = f"  [{p.reason}]" if p.reason and p.vary else ""
            ci = f"  95%: [{p.ci95[0]:.6g}, {p.ci95[1]:.6g}]" if p.ci95 is not None else ""
            lines.append(f"    {k:>{w}} = {_pm(p.value, p.stderr, p.unit)}{_in_length(p)}{ci}{tag}{why}")
    for title, group in (("derived", r.derived), ("observables", r.observables)):
        if group:
            lines.append(f"  [[{title}]]")
            w = max(len(k) for k in group)
            for k, q in group.items():
                lines.append(f"    {k:>{w}} = {_pm(q.value, q.stderr, q.unit)}{_in_length(q)}")
    if r.fidelities and r.profiles is None:
        lines.append("  [[fidelities]] (each at its own optimum)")
        for f in r.fidelities:
            lines.append(f"    {f['fidelity']:>10}: chi2 = {f['chi2']:.6g}, AIC = {f['aic']:.6g} ({f['status']})")
    for name, test in (r.tests or {}).items():
        if "verdict" in test:
            lines.append(f"  [[test {name}]] {test['verdict']}")
    if r.cutoff:
        c = r.cutoff
        lines.append(f"  [[cutoff]] {c['constraints']} run(s) constrain h_stop/h_start: "
                     f"{len(c['active'])} active, {len(c['unreconciled'])} unreconciled")
        if "scale_bracket" in c:
            b = c["scale_bracket"]
            # digits enough to resolve the bracket's width (two beyond it): [0.9999931, 1.000006)
            span, top = b["max"] - b["min"], max(abs(b["max"]), abs(b["min"]))
            k = 4 if not (span > 0 and top > 0) else min(12, max(4, 2 + math.ceil(-math.log10(span / top))))
            lines.append(f"    the runs allow {b['parameter']} in [{b['min']:.{k}g}, {b['max']:.{k}g}) at the "
                         f"fitted beta/{b['parameter']}")
    if r.profiles is not None:
        fr = r.profiles
        lines.append(f"  [[profiles]] {len(fr)} profiles (profiles.csv)")
        cols = [c for c in fr.names if c in ("profile_id", "fidelity", "status", "theta_deg", "h", "lam",
                                              "lam_star", "xi", "v_slip", "depth_half", "chi2")]
        shown = min(len(fr), 12)
        widths = {c: max(len(c), *(len(_cell(fr[c][i])) for i in range(shown))) for c in cols}
        lines.append("    " + "  ".join(c.rjust(widths[c]) for c in cols))
        for i in range(shown):
            lines.append("    " + "  ".join(_cell(fr[c][i]).rjust(widths[c]) for c in cols))
        if len(fr) > shown:
            lines.append(f"    ... and {len(fr) - shown} more")
    post = r.extra.get("posterior")
    if post and post.get("summary"):
        n_div = sum(post.get("divergences") or [])
        lines.append(f"  [[posterior]] {post['num_chains']} chains x {post['num_samples']} draws, "
                     f"{n_div} divergent transition(s) ({post['file']})")
        w = max(len(k) for k in post["summary"])
        for k, row in post["summary"].items():
            unit = r.parameters[k].unit if k in r.parameters and r.parameters[k].unit else ""
            lines.append(f"    {k:>{w}} = {_pm(row['mean'], row['sd'], unit)}  94%: [{row['q3%']:.6g}, "
                         f"{row['q97%']:.6g}]  r_hat {row['r_hat']:.3f}  ess_bulk {row['ess_bulk']:.0f}  "
                         f"ess_tail {row['ess_tail']:.0f}")
    for n in r.notes:
        lines.append(f"  note: {n}")
    return "\n".join(lines)


def _cell(x) -> str:
    if isinstance(x, float):
        return "n/a" if not math.isfinite(x) else f"{x:.4g}"
    try:
        f = float(x)
        if not isinstance(x, (str, bool)) and math.isfinite(f):
            return f"{f:.4g}"
    except (TypeError, ValueError):
        pass
    return str(x)
