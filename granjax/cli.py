"""The ``granjax`` command line: fit, simulate, validate and compare scenes.

Exit codes: 0 success; 2 bad input (scene file, tables, units, parameters, an unusable --out:
one paragraph naming file, row and column, no traceback, nothing written); 1 the fit failed
(did not converge, or the model has no solution for the data: the result is written and says
so); 3 an internal error (a bug: set GRANJAX_DEBUG=1 for the traceback); 128 + N on signal N
(130 for Ctrl-C), with one line and no partial output.

Start-up: ``--help``, ``validate`` and every argument, schema or table error import neither
JAX nor matplotlib; the signal handling is installed before anything else is imported.
"""

from __future__ import annotations

import signal

if __name__ == "__main__" and hasattr(signal, "pthread_sigmask"):
    # python -m granjax.cli: Ctrl-C and SIGTERM are held from this module's first line, so one
    # that arrives while the imports below run is received by main()'s handler (_signals.install)
    # instead of raising KeyboardInterrupt in an import (which a loaded machine makes long enough
    # to be hit)
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})

import os  # noqa: E402
import sys  # noqa: E402

from . import _signals  # noqa: E402  (stdlib only: installed by main() before anything heavy is imported)
from ._text import safe  # noqa: E402

EXIT_OK, EXIT_FAIL, EXIT_INPUT, EXIT_BUG = 0, 1, 2, 3

DESCRIPTION = """\
Fit the Tkachenko-Putkaradze mesoscopic model of granular flows to lab tables.

A scene file (TOML) names the scene kind, the data tables, their units, the model options and
the parameters. Couette scenes take tables `velocity` (n or y, v, optional v_err) and `density`
(n or y, rho, optional rho_err); incline scenes take `flow` (theta_deg, h, u, optional u_err),
`h_stop` (theta_deg, h_stop), `h_start` (theta_deg, h_start) and `profile` (theta_deg, h, z, v;
many profiles with a profile_id column or several files). Tables are CSV (',' or ';'), TSV or
Parquet. The order of the rows never matters.

Example scene (couette):

    scene = "couette"
    fidelity = "auto"          # one_sided | symmetric | coupled | auto (each fitted, chosen by AIC)
    lam_link = "shared"        # joint tables: one lam (shared) or lam_v, lam_rho (separate)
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
    flow_rule = "proportional" # proportional: Fr = beta h/h_stop | offset: beta h/h_stop - Gamma
    h_start_law = "free"       # free: own parameters | tied: h_stop shifted by mu_3 - mu_1
    profile_xi = "per_angle"   # per_angle: one xi per angle | tied: xi from the flow rule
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

{table_options}
The tables present decide the parameters; a parameter no table constrains is an error.
Without an error column the errors follow a documented rule (see result.json: tables.*.errors).
Limits: 2,000,000 rows and 256 MiB per table file, layer indices up to 10^6; only regular files are read.
Every scene key with its meaning: `granjax keys` (the same text as docs/keys.md). A commented
scene for your own table, from its header line: `granjax init couette|incline TABLE`.

Results: result.json (schema granjax/schemas/result.json), the data with model values, bands and
residuals as CSV, model curves as CSV, one row per profile in profiles.csv, and PNG figures, each
with a CSV of the same name holding exactly what is plotted (columns panel, series, x, y, y_err).
--out may be a new folder, an empty one, or one holding an earlier granjax result (replaced
whole); granjax never deletes or overwrites a file it did not write. Output is atomic: all files
or none.

Compiled programs are cached in $GRANJAX_CACHE_DIR (default $XDG_CACHE_HOME/granjax or
~/.cache/granjax; GRANJAX_CACHE_DIR=off disables it), so later runs start faster.

Exit codes: 0 ok, 2 bad input, 1 fit failed (not converged or no model solution; the result is
written), 3 internal error, 130 interrupted.
"""


def _table_options() -> str:
    """The [data.<table>] keys for --help, from the scene schema (so that the help cannot drift
    from what the loader takes): each key with its values, or the first words of its meaning.
    Read as JSON here: --help imports nothing heavy."""
    import json
    import textwrap
    from importlib import resources

    scene = json.loads(resources.files("granjax").joinpath("schemas", "scene.json").read_text("utf-8"))
    parts = []
    for key, node in scene["$defs"]["table"]["properties"].items():
        what = node.get("description", "").split(":")[0].split(";")[0].split(", ")[0]
        what = what if len(what) <= 48 else what.split(" (")[0]
        if "enum" in node:
            what = "|".join(node["enum"]) + (f": {what}" if what else "")
        parts.append(f"{key} ({what})" if what else key)
    text = "Table options (keys of [data.<table>]): " + ", ".join(parts) + "."
    return "\n".join(textwrap.wrap(text, 96, break_long_words=False, break_on_hyphens=False))


def _temperatures(text):
    """``--posterior-temperatures``: ``auto`` or an integer >= 1."""
    import argparse

    if text == "auto":
        return text
    try:
        k = int(text)
    except ValueError:
        k = 0
    if k < 1:
        raise argparse.ArgumentTypeError(f"expected auto or an integer >= 1, got {text!r}")
    return k


def _width(text):
    """``--posterior-cutoff-width``: a number > 0."""
    import argparse
    import math

    try:
        s = float(text)
    except ValueError:
        s = math.nan
    if not (math.isfinite(s) and s > 0):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return s


def _parser():
    import argparse

    from . import __version__

    p = argparse.ArgumentParser(prog="granjax", description=DESCRIPTION.replace("{table_options}", _table_options()),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"granjax {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    def common(sp, out=True):
        sp.add_argument("scene", metavar="SCENE", help="scene file (TOML)")
        if out:
            sp.add_argument("--out", metavar="DIR", default=None,
                            help="output folder (default: out/ beside the scene file): new, empty, or "
                            "holding an earlier granjax result")
        sp.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")

    f = sub.add_parser("fit", help="fit the scene and write result.json, CSV tables and figures",
                       description="Fit the scene's model to its tables. Writes DIR/result.json "
                       "(values, errors, statistics, status, options, chosen fidelity, versions), "
                       "DIR/<table>.csv (data, model, band, residuals), DIR/model.csv, DIR/profiles.csv "
                       "for multi-profile tables, and PNG figures with their source CSV. Exit 1 if "
                       "the fit did not converge or the model has no solution (the result is written).")
    common(f)
    f.add_argument("--fidelity", choices=["one_sided", "symmetric", "coupled", "auto"],
                   help="override the scene's fidelity (Couette)")
    f.add_argument("--scale-errors", action="store_true",
                   help="error columns only weight the points: estimate their common scale from the "
                   "scatter (rescale the covariance by the reduced chi-square; the result says so). "
                   "For a goodness-of-fit note that says the error bars are under- or overstated")
    f.add_argument("--no-plots", action="store_true", help="do not write figures")
    f.add_argument("--no-progress", action="store_true", help="no progress bars (on a terminal) or lines (every 5 s elsewhere)")
    f.add_argument("--posterior", action="store_true",
                   help="also sample the posterior (NUTS): posterior.csv (the draws), its summary in "
                   "result.json, a corner plot posterior.png")
    f.add_argument("--posterior-samples", type=int, default=1000, metavar="N",
                   help="draws per chain after as many warmup steps (default 1000, 4 chains)")
    f.add_argument("--posterior-temperatures", type=_temperatures, default="auto", metavar="K",
                   help="replicas per chain for replica exchange (parallel tempering), which weighs "
                   "separated modes; 1: NUTS alone; auto (default): NUTS, and replica exchange "
                   "again if the NUTS chains disagree (R-hat >= 1.01)")
    f.add_argument("--posterior-cutoff-width", type=_width, default=0.01, metavar="S",
                   help="incline flow tables: the width in ln h of the cutoff constraints in the "
                   "posterior (default 0.01: a run that flowed has h_stop(theta) < h to within 1 %% "
                   "of h; the fit itself keeps them hard)")
    s = sub.add_parser("simulate", help="write model curves for the scene's parameter values",
                       description="Evaluate the model at the scene's parameter values (their "
                       "`value`s; no fit) and write DIR/result.json (status simulate) and CSV curves.")
    common(s)
    s.add_argument("--fidelity", choices=["one_sided", "symmetric", "coupled"],
                   help="fidelity of the Couette model (default: the scene's; auto -> one_sided)")
    s.add_argument("--no-plots", action="store_true", help="do not write figures")
    v = sub.add_parser("validate", help="check the scene file and its tables, fit nothing",
                       description="Check the scene against granjax/schemas/scene.json, every "
                       "table (columns, numbers, NaN, error bars, duplicate layers, limits, units, "
                       "plausibility) and the parameters (names, bounds), exactly as `fit` does, "
                       "without fitting. Exit 0 if valid, 2 otherwise.")
    common(v, out=False)
    c = sub.add_parser("compare", help="rank the scene's candidate models by AIC/BIC",
                       description="Couette: every fidelity against a pure exponential and a Gaussian "
                       "(velocity table, same error bars). Incline: the three xi families (rational, "
                       "exponential, power), the proportional and offset flow rules, per_angle and tied "
                       "profile xi, and Bagnold against a linear profile. Prints the table ranked by "
                       "AIC; --out DIR also writes DIR/compare.csv.")
    common(c)
    c.add_argument("--no-progress", action="store_true", help="no progress bars")
    sub.add_parser("keys", help="print every scene key with its type and meaning",
                   description="Print the reference of every scene-file key (markdown: one section per "
                   "scene section, one line per key with its values, range, default and meaning), "
                   "generated from granjax/schemas/scene.json; docs/keys.md holds the same text.")
    i = sub.add_parser("init", help="write a commented scene template for a table, from its header",
                       description="Read the header line of TABLE (CSV or TSV: ',', ';' or tab between "
                       "fields), map its columns to the scene kind's tables (aliases where the names "
                       "differ) and print a scene file that loads it, every optional key commented out "
                       "with its meaning. Check it with `granjax validate`. Exit 2 on bad input.")
    i.add_argument("kind", metavar="KIND", help="the scene kind: couette or incline")
    i.add_argument("table", metavar="TABLE", help="the table whose header line is read")
    i.add_argument("--out", metavar="FILE", default=None,
                   help="write the scene to FILE (a new file: never over an existing one) instead of "
                   "printing it; the table's path is then relative to FILE's folder")
    from ._many import add_parser as add_fit_many

    add_fit_many(sub)
    return p


def _say(args, text):
    """Print ``text`` (unless -q), its control characters escaped: a scene's title, a path or a
    column name from the user never reaches the terminal raw."""
    if not getattr(args, "quiet", False):
        from ._text import safe_lines

        print(safe_lines(text), flush=True)


def _default_out(scene: str):
    from pathlib import Path

    return Path(scene).resolve().parent / "out"


def _figures(args):
    if getattr(args, "no_plots", False):
        return None
    from .plot import write_scene_plots

    return write_scene_plots


def _run(args) -> int:
    if args.command in ("keys", "init"):
        return _keys_command(args)
    from .scene import _api
    from .scene._output import check_output_dir

    if args.command == "validate":
        sc = _api.validate_scene(args.scene)
        tables = ", ".join(f"{k} ({t.n_rows} rows" + (f", {t.n_profiles} profiles" if t.multi else "") + ")"
                           for k, t in sc.tables.items())
        _say(args, f"{safe(args.scene, 400)}: valid {sc.kind} scene; tables: {tables}"
             + "".join(f"\n  note: {n}" for n in sc.notes))  # the notes a fit's report gives
        return EXIT_OK
    from ._errors import DataError, OutputError, ParameterError

    out = args.out if getattr(args, "out", None) is not None else _default_out(args.scene)
    out_error = None
    if args.command in ("fit", "simulate") or args.out is not None:
        try:
            check_output_dir(out)  # before any work: a wrong --out is reported at once
        except OutputError as exc:
            out_error = exc
    try:
        scene = _api.validate_scene(args.scene)  # every input check, before JAX is imported
    except (DataError, ParameterError) as exc:
        if out_error is not None:  # both wrong: say both at once, not one per run
            raise type(exc)(f"{exc} (and --out: {out_error})") from exc
        raise
    if out_error is not None:
        raise out_error
    if args.command == "fit":
        progress = False if args.no_progress or args.quiet else None
        post = ({"num_samples": args.posterior_samples, "num_warmup": args.posterior_samples,
                 "temperatures": args.posterior_temperatures,
                 "cutoff_width": args.posterior_cutoff_width} if args.posterior else None)
        res = _api.fit_scene(scene, fidelity=args.fidelity, progress=progress, posterior=post,
                             scale_errors=True if args.scale_errors else None)
        path = res.write(out, figures=_figures(args))
        _say(args, res.report())
        _say(args, f"wrote {safe(path, 400)}/result.json")
        if res.failed:
            print("granjax: failed: " + _message(res.failure() + f" (the result is in {path})"), file=sys.stderr)
            return EXIT_FAIL
        return EXIT_OK
    if args.command == "simulate":
        res = _api.simulate_scene(scene, fidelity=args.fidelity)
        path = res.write(out, figures=_figures(args))
        _say(args, f"wrote {safe(path, 400)}/result.json and {len(res.curves)} table(s)")
        return EXIT_OK
    if args.command == "compare":
        table = _api.compare_scene(scene)
        if args.out is not None:
            from .scene._output import write_output_dir

            write_output_dir(out, lambda tmp: table.to_csv(tmp / "compare.csv"))
        _say(args, _compare_text(table))
        return EXIT_OK
    raise AssertionError(args.command)


def _keys_command(args) -> int:
    """``granjax keys`` (the key reference) and ``granjax init KIND TABLE [--out FILE]``."""
    from .scene import _keys

    if args.command == "keys":
        sys.stdout.write(_keys.reference())
        return EXIT_OK
    text = _keys.init_scene(args.kind, args.table, out=args.out)
    if args.out is None:
        sys.stdout.write(text)
    else:
        print(f"wrote {safe(args.out, 400)}; check it with: granjax validate {safe(args.out, 400)}")
    return EXIT_OK


def _compare_text(table) -> str:
    cols = ["data", "rank", "model", "k", "n", "chi2", "aic", "delta_aic", "bic", "status"]

    def cell(x):
        if isinstance(x, float):
            return "n/a" if x != x else f"{x:.4g}"
        return "" if x is None else str(x)

    rows = [[cell(table[c][i]) for c in cols] for i in range(len(table))]
    widths = [max(len(c), *(len(r[j]) for r in rows)) if rows else len(c) for j, c in enumerate(cols)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(cols, widths))]
    lines += ["  ".join(x.rjust(w) for x, w in zip(r, widths)) for r in rows]
    from .fit._stats import aic_convention

    lines.append(f"({aic_convention()}; plus 2 sum ln sigma of the tables whose weights are refined from "
                 "the fit; chi2 is with the estimated error scale where one is)")
    lines.append("\nparameters:")
    lines += [f"  {table['data'][i]} / {table['model'][i]}: {table['parameters'][i]}" for i in range(len(table))]
    return "\n".join(lines)


def _message(text) -> str:
    import textwrap

    from ._text import safe_message

    return textwrap.fill(safe_message(text), width=100, break_long_words=False, break_on_hyphens=False)


def main(argv=None) -> int:
    """Console entry point ``granjax`` (returns the exit code).

    Called without ``argv`` (the console script, ``python -m granjax.cli``) it first routes
    SIGINT/SIGTERM/SIGHUP to the clean-exit thread of :mod:`granjax._signals` (not for
    ``fit-many``: its worker processes would inherit the blocked signals, and it stops them
    itself, see :mod:`granjax._many`)."""
    if argv is None:
        if sys.argv[1:2] != ["fit-many"]:  # fit-many stops its cluster itself on Ctrl-C
            _signals.install()
        else:  # until fit-many's own guard takes over: SIGTERM/SIGHUP as Ctrl-C is
            _stop_like_sigint()
        code = _main(None)
        # every file is written and closed: skip the interpreter's teardown (and JAX's, which
        # frees compiled programs one by one) and end the process now
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return _main(argv)


class _Stopped(KeyboardInterrupt):
    """A termination signal (SIGTERM, SIGHUP) raised like Ctrl-C; ``signum`` says which."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


def _stop_like_sigint() -> None:
    """SIGTERM and SIGHUP raise :class:`_Stopped` in the main thread, as SIGINT raises
    KeyboardInterrupt (a SIGHUP ignored at launch, as under nohup, stays ignored)."""
    import signal

    def stop(signum, frame):
        raise _Stopped(signum)

    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None and (name != "SIGHUP" or signal.getsignal(sig) is not signal.SIG_IGN):
            signal.signal(sig, stop)


def _main(argv) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_INPUT
    from ._errors import DataError, GranjaxError, OutputError, ParameterError

    try:
        if args.command == "fit-many":  # granjax/_many.py: its own exit codes and Ctrl-C line
            from ._many import main as fit_many

            return fit_many(args)
        return _run(args)
    except (DataError, ParameterError, OutputError) as exc:
        print("granjax: error: " + _message(exc), file=sys.stderr)
        return EXIT_INPUT
    except GranjaxError as exc:
        print("granjax: failed: " + _message(exc), file=sys.stderr)
        return EXIT_FAIL
    except KeyboardInterrupt as exc:  # where the signal thread is not installed (fit-many, non-POSIX)
        print("granjax: interrupted (no output written)", file=sys.stderr)
        return 128 + int(getattr(exc, "signum", 2))
    except Exception as exc:  # noqa: BLE001 - the last line of defence: a bug, said as one
        if os.environ.get("GRANJAX_DEBUG"):
            raise
        print(f"granjax: internal error ({type(exc).__name__}: {_message(exc)}); this is a bug, "
              "rerun with GRANJAX_DEBUG=1 for the traceback", file=sys.stderr)
        return EXIT_BUG


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
