"""The ``granjax`` command line: fit, simulate, validate and compare scenes.

Exit codes: 0 success; 2 bad input (scene file, tables, units, parameters: one paragraph naming
file, row and column, no traceback, no output files); 1 the fit or model failed (no solution,
no convergence possible); 3 an internal error (a bug: set GRANJAX_DEBUG=1 for the traceback).
"""

from __future__ import annotations

import argparse
import os
import sys
import textwrap
from pathlib import Path

EXIT_OK, EXIT_FAIL, EXIT_INPUT, EXIT_BUG = 0, 1, 2, 3

DESCRIPTION = """\
Fit the Tkachenko-Putkaradze mesoscopic model of granular flows to lab tables.

A scene file (TOML) names the scene kind, the data tables, their units, the model options and
the parameters. Couette scenes take tables `velocity` (n or y, v, optional v_err) and `density`
(n or y, rho, optional rho_err); incline scenes take `flow` (theta_deg, h, u, optional u_err),
`h_stop` (theta_deg, h_stop), `h_start` (theta_deg, h_start) and `profile` (theta_deg, h, z, v;
many profiles with a profile_id column or several files). Tables are CSV or Parquet.

Example scene (couette):

    scene = "couette"
    fidelity = "auto"          # one_sided | symmetric | coupled | auto
    [units]
    length = "d"               # d | um | mm | cm | m (with bead_diameter for y columns)
    [data.velocity]
    path = "velocity.csv"
    error_model = { relative = 0.05, floor = "auto" }   # used only without a v_err column
    [data.density]
    path = "density.csv"
    columns = { rho = "solid_fraction" }                # canonical = name in the file
    [parameters]
    lam = { value = 2.0, min = 0.02, max = 200 }
    lam_star = { value = 1.0, min = 0.02, max = 200 }

Example scene (incline):

    scene = "incline"
    xi_family = "rational"     # rational (mu_1, mu_2, L) | exponential (mu_1, mu_2, A) | power (mu_0, xi_0, nu)
    froude = "gh_cos"          # gh: u/sqrt(g h) | gh_cos: u/sqrt(g h cos theta)
    [units]
    length = "mm"
    velocity = "m/s"
    g = 9.81                   # m/s^2
    [data.h_stop]
    path = "h_stop.csv"
    [data.flow]
    path = "flows.csv"
    keep = { ke_rel_change = { min = -0.1 } }           # row filter
    [data.profile]
    path = "profile.csv"
    constants = { theta_deg = 26.0, h = 10.0 }          # columns with one value

Table options: path (file, list or glob), format (csv|parquet), columns (aliases), constants,
keep (row filter), y (Couette: y = scale*|wall_at - column|), error_model (relative, floor).
The tables present decide the parameters; a parameter no table constrains is an error.
Without an error column the errors follow a documented rule (see result.json: tables.*.errors).

Results: result.json (schema granjax/schemas/result.json), the data with model values and
residuals as CSV, model curves as CSV, one row per profile in profiles.csv, and PNG plots when
granjax.plot is available. Output is written atomically: all files or none.

JAX compilation is cached in $GRANJAX_CACHE_DIR (default $XDG_CACHE_HOME/granjax/jax or
~/.cache/granjax/jax; GRANJAX_CACHE_DIR=off disables it), so later runs start faster.

Exit codes: 0 ok, 2 bad input, 1 fit/model failure, 3 internal error.
"""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="granjax", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    from . import __version__

    p.add_argument("--version", action="version", version=f"granjax {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    def common(sp, out=True):
        sp.add_argument("scene", metavar="SCENE", help="scene file (TOML)")
        if out:
            sp.add_argument("--out", metavar="DIR", default=None,
                            help="output folder (default: out/ beside the scene file); replaced atomically")
        sp.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")

    f = sub.add_parser("fit", help="fit the scene and write result.json, CSV curves and plots",
                       description="Fit the scene's model to its tables. Writes DIR/result.json "
                       "(values, errors, statistics, options, chosen fidelity, versions), "
                       "DIR/<table>.csv (data, model, residuals), DIR/model.csv, DIR/profiles.csv "
                       "for multi-profile tables, and PNG plots if granjax.plot is installed.")
    common(f)
    f.add_argument("--fidelity", choices=["one_sided", "symmetric", "coupled", "auto"],
                   help="override the scene's fidelity (Couette)")
    f.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    f.add_argument("--no-progress", action="store_true", help="no progress bars")
    s = sub.add_parser("simulate", help="write model curves for the scene's parameter values",
                       description="Evaluate the model at the scene's parameter values (their "
                       "`value`s; no fit) and write DIR/result.json (status simulate) and CSV curves.")
    common(s)
    s.add_argument("--fidelity", choices=["one_sided", "symmetric", "coupled"],
                   help="fidelity of the Couette model (default: the scene's; auto -> one_sided)")
    s.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    v = sub.add_parser("validate", help="check the scene file and its tables, fit nothing",
                       description="Check the scene against granjax/schemas/scene.json, every "
                       "table against its schema (columns, numbers, NaN, error bars, duplicate "
                       "layers, table size), the units and the parameters (names, bounds). Exit 0 "
                       "if valid, 2 otherwise.")
    common(v, out=False)
    c = sub.add_parser("compare", help="rank the scene model against baselines by AIC/BIC",
                       description="Couette: the scene model vs a pure exponential and a Gaussian "
                       "(velocity table, same error bars). Incline: the three xi families "
                       "(rational, exponential, power) on flow/h_stop/h_start tables, and the "
                       "Bagnold vs a linear profile on profile tables. Prints the table ranked by "
                       "AIC; --out DIR also writes DIR/compare.csv.")
    common(c)
    c.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def _default_out(scene: str) -> Path:
    return Path(scene).resolve().parent / "out"


def _say(args, text):
    if not getattr(args, "quiet", False):
        print(text)


def _run(args) -> int:
    from ._cache import enable_compilation_cache

    enable_compilation_cache()
    from .scene import compare_scene, fit_scene, simulate_scene, validate_scene

    if args.command == "validate":
        sc = validate_scene(args.scene)
        tables = ", ".join(f"{k} ({len(t.df)} rows" + (f", {t.n_profiles} profiles" if t.multi else "") + ")"
                           for k, t in sc.tables.items())
        _say(args, f"{args.scene}: valid {sc.kind} scene; tables: {tables}")
        return EXIT_OK
    out = Path(args.out) if getattr(args, "out", None) else _default_out(args.scene)
    if args.command == "fit":
        progress = False if args.no_progress or args.quiet else None
        res = fit_scene(args.scene, fidelity=args.fidelity, progress=progress)
        path = res.write(out, plots=not args.no_plots)
        _say(args, res.report())
        _say(args, f"wrote {path}/result.json")
        return EXIT_OK
    if args.command == "simulate":
        res = simulate_scene(args.scene, fidelity=args.fidelity)
        path = res.write(out, plots=not args.no_plots)
        _say(args, f"wrote {path}/result.json and {len(res.curves)} curve file(s)")
        return EXIT_OK
    if args.command == "compare":
        import pandas as pd

        progress = False if args.no_progress or args.quiet else None
        df = compare_scene(args.scene, progress=progress)
        if args.out:
            from .scene._result import write_atomically

            write_atomically(out, lambda tmp: df.to_csv(Path(tmp) / "compare.csv", index=False))
        cols = ["data", "rank", "model", "k", "n", "chi2", "aic", "delta_aic", "bic", "delta_bic", "converged"]
        with pd.option_context("display.width", 160, "display.max_columns", 20):
            _say(args, df[cols].to_string(index=False, float_format=lambda v: f"{v:.4g}"))
            _say(args, "\nparameters:\n" + "\n".join(f"  {r.data} / {r.model}: {r.parameters}"
                                                     for r in df.itertuples()))
        return EXIT_OK
    raise AssertionError(args.command)


def _paragraph(text: str) -> str:
    return textwrap.fill(" ".join(str(text).split()), width=100)


def main(argv=None) -> int:
    """Console entry point ``granjax`` (returns the exit code)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_INPUT
    from ._errors import DataError, GranjaxError, ParameterError

    try:
        return _run(args)
    except (DataError, ParameterError) as exc:
        print("granjax: error: " + _paragraph(exc), file=sys.stderr)
        return EXIT_INPUT
    except GranjaxError as exc:
        print("granjax: failed: " + _paragraph(exc), file=sys.stderr)
        return EXIT_FAIL
    except KeyboardInterrupt:
        print("granjax: interrupted (no output written)", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001
        if os.environ.get("GRANJAX_DEBUG"):
            raise
        print(f"granjax: internal error ({type(exc).__name__}: {_paragraph(exc)}); this is a bug, "
              "rerun with GRANJAX_DEBUG=1 for the traceback", file=sys.stderr)
        return EXIT_BUG


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
