"""``make demo`` / ``python -m granjax.demo [FITS_DIR]``: fit every fits/*/scene.toml and print a table.

Each fit's full output (result.json, CSV curves, plots when available) goes to
``fits/<name>/out/`` (ignored by git), exactly as ``granjax fit fits/<name>/scene.toml`` writes it.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path


def _fits_dir(argv) -> Path:
    if argv:
        return Path(argv[0])
    for cand in (Path(__file__).resolve().parents[1] / "fits", Path.cwd() / "fits"):
        if cand.is_dir():
            return cand
    raise SystemExit("granjax.demo: no fits/ folder found (give its path)")


def _fmt(v, e):
    if v is None:
        return "n/a"
    if e is None or not isinstance(e, float) or not math.isfinite(e):
        return f"{v:.4g} (at bound/fixed)"
    return f"{v:.4g} ± {e:.2g}"


def main(argv=None) -> int:
    from ._cache import enable_compilation_cache
    from ._errors import GranjaxError
    from .scene import fit_scene

    argv = sys.argv[1:] if argv is None else argv
    enable_compilation_cache()
    root = _fits_dir(argv)
    scenes = sorted(root.glob("*/scene.toml"))
    failures = 0
    print(f"granjax demo: {len(scenes)} scenes in {root}\n")
    for sc in scenes:
        t0 = time.perf_counter()
        try:
            res = fit_scene(sc, progress=False)
            res.write(sc.parent / "out")
        except GranjaxError as exc:
            failures += 1
            print(f"== {sc.parent.name}: FAILED: {exc}\n")
            continue
        dt = time.perf_counter() - t0
        st = res.statistics
        head = f"== {sc.parent.name} ({res.model}; {dt:.1f} s)"
        if res.options.get("fidelity"):
            head += f"; fidelity {res.options['fidelity']}"
        print(head)
        for k, p in res.parameters.items():
            if p.get("vary", True):
                print(f"   {k:>12} = {_fmt(p['value'], p.get('stderr'))}")
        for k, p in res.derived.items():
            print(f"   {k:>12} = {_fmt(p['value'], p.get('stderr'))}  (derived)")
        if st.get("chi2") is not None:
            print(f"   chi2/dof = {st['chi2']:.4g}/{st['dof']}, AIC = {st['aic']:.4g}")
        if res.batch is not None:
            b = res.batch
            for r in b.itertuples():
                print(f"   {r.profile_id:>24}: theta {r.theta_deg:g} deg, h {r.h:.4g}: amplitude "
                      f"{_fmt(r.amplitude, r.amplitude_err)}, xi {_fmt(r.xi, r.xi_err)}")
        print()
    return 1 if failures else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
