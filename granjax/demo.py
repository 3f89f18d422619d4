"""``make demo`` / ``python -m granjax.demo [--readme] [FITS_DIR]``: fit every fits/*/scene.toml.

Each fit's full output (result.json, CSV tables, figures with their data) goes to
``fits/<name>/out/`` (ignored by git), exactly as ``granjax fit fits/<name>/scene.toml`` writes it,
and the numbers are printed. ``--readme`` also rewrites the numbers block of each folder's
README.md (between the ``granjax:numbers`` markers) from the fit; ``tests/test_fits.py`` checks
that every README's block is what the fit gives.
"""

from __future__ import annotations

import math
import re
import sys
import time
from pathlib import Path

BEGIN = "<!-- granjax:numbers: written by `python -m granjax.demo --readme`, checked by tests/test_fits.py -->"
END = "<!-- /granjax:numbers -->"


def _fits_dir(args) -> Path:
    if args:
        return Path(args[0])
    for cand in (Path.cwd() / "fits", Path(__file__).resolve().parents[1] / "fits"):
        if cand.is_dir():
            return cand
    raise SystemExit("granjax.demo: no fits/ folder found (give its path)")


def _pm(value, err, unit="") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    u = f" {unit}" if unit and unit not in ("arbitrary",) else ""
    if err is None or not math.isfinite(err):
        return f"{value:.5g}{u} (no error bar)"
    return f"{value:.5g} ± {err:.2g}{u}"


def numbers_block(result) -> str:
    """The README's numbers, as markdown, from a fit result."""
    st = result.statistics
    lines = [BEGIN, ""]
    lines.append(f"Status: **{st.status.replace('_', ' ')}** ({st.message}).")
    if st.chi2 is not None:
        lines.append(f"chi2 = {st.chi2:.5g}, dof = {st.dof}, chi2/dof = {st.redchi:.4g}, AIC = {st.aic:.5g}, "
                     f"BIC = {st.bic:.5g}" + ("" if st.absolute_sigma else " (error scale estimated from the scatter)")
                     + ".")
    if result.options.get("fidelity"):
        lines.append(f"Fidelity: {result.options['fidelity']} ({result.options.get('fidelity_reason')}).")
    lines.append("")
    rows = []
    for k, p in result.parameters.items():
        rows.append((k, _pm(p.value, p.stderr, p.unit) + ("" if p.vary else " fixed")
                     + (f" [{p.reason}]" if p.reason and p.vary else "")))
    for group, tag in ((result.derived, "derived"), (result.observables, "observable")):
        for k, q in group.items():
            text = _pm(q.value, q.stderr, q.unit)
            if q.length_unit is not None and q.value_length is not None:
                text += f" = {_pm(q.value_length, q.stderr_length, q.length_unit)}"
            rows.append((f"{k} ({tag})", text))
    if rows:
        lines += ["| quantity | value |", "|---|---|"] + [f"| {a} | {b} |" for a, b in rows]
        lines.append("")
    for name, test in (result.tests or {}).items():
        if test.get("verdict"):
            lines.append(f"Test {name}: {test['verdict']}")
            lines.append("")
    if result.profiles is not None:
        fr = result.profiles
        cols = [c for c in fr.names if c in ("profile_id", "fidelity", "status", "theta_deg", "h", "lam", "lam_star",
                                              "depth_half", "xi", "xi_err", "v_slip", "chi2")]
        lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for i in range(min(len(fr), 20)):
            lines.append("| " + " | ".join(_cell(fr[c][i]) for c in cols) + " |")
        lines.append("")
    if result.cutoff:
        c = result.cutoff
        lines.append(f"Cutoff: {c['constraints']} runs constrain h_stop/h_start; {len(c['active'])} active, "
                     f"{len(c['unreconciled'])} unreconciled.")
        lines.append("")
    lines.append(END)
    return "\n".join(lines)


def _cell(x) -> str:
    if isinstance(x, str):
        return x
    try:
        f = float(x)
    except (TypeError, ValueError):
        return str(x)
    return "n/a" if not math.isfinite(f) else f"{f:.5g}"


def replace_block(text: str, block: str) -> str:
    if BEGIN in text and END in text:
        return re.sub(re.escape(BEGIN) + r".*?" + re.escape(END), lambda m: block, text, flags=re.S)
    return text.rstrip("\n") + "\n\n" + block + "\n"


def main(argv=None) -> int:
    from ._errors import GranjaxError
    from .plot import write_scene_plots
    from .scene import fit_scene

    argv = sys.argv[1:] if argv is None else list(argv)
    readme = "--readme" in argv
    argv = [a for a in argv if a != "--readme"]
    root = _fits_dir(argv)
    scenes = sorted(root.glob("*/scene.toml"))
    failures = 0
    print(f"granjax demo: {len(scenes)} scenes in {root}\n", flush=True)
    for sc in scenes:
        t0 = time.perf_counter()
        try:
            res = fit_scene(sc, progress=False)
            res.write(sc.parent / "out", figures=write_scene_plots)
        except GranjaxError as exc:
            failures += 1
            print(f"== {sc.parent.name}: FAILED: {exc}\n", flush=True)
            continue
        failures += res.failed
        print(f"== {sc.parent.name} ({time.perf_counter() - t0:.1f} s): {res.model}")
        print(res.report())
        print(flush=True)
        if readme:
            path = sc.parent / "README.md"
            path.write_text(replace_block(path.read_text(), numbers_block(res)))
    return 1 if failures else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
