"""``granjax fit-many``: many scene files fitted over a Dask cluster, one result folder each.

Each scene is one task that calls :func:`granjax.fit_scene` inside a worker process and writes
the scene's folder there (the files ``granjax fit`` writes); a worker imports JAX once and keeps
its compiled programs for the scenes that follow. Without ``--scheduler`` the tasks run on a
``dask.distributed.LocalCluster`` of worker processes on this machine; with it, on the cluster
of an existing scheduler, whose workers must see the scene files and DIR at the same paths (a
shared file system) and run the same granjax. Without dask installed the scenes are fitted one
after the other in this process.

The output folder DIR holds one folder per scene (:func:`folder_names`), ``summary.csv`` (one row
per scene, :data:`COLUMNS` and then ``<name>``, ``<name>_err`` for every parameter of any scene)
and the marker file :data:`MARKER` (the folders fit-many wrote there). DIR must be new, empty or
an earlier fit-many output; nothing else in it is ever replaced.

This module imports neither JAX nor dask at import time (``granjax --help`` stays fast); the
worker side is :func:`fit_one`.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import re
import signal
import sys
import threading
import uuid
from pathlib import Path

__all__ = ["COLUMNS", "MARKER", "SUMMARY", "add_parser", "fit_one", "fit_many", "folder_names",
           "main"]

SUMMARY = "summary.csv"
MARKER = ".granjax-fit-many"
MARKER_FORMAT = "granjax-fit-many/1"
COLUMNS = ("scene", "status", "message", "chi2")
#: status -> exit code: a scene's error class as ``granjax fit`` reports it
STATUS_EXIT = {"ok": 0, "bad_input": 2, "fit_failed": 1, "internal_error": 1}
#: how long ``--scheduler ADDRESS`` may take to answer
SCHEDULER_TIMEOUT = "20s"

HELP = "fit many scene files, in parallel over a Dask cluster, into one folder with a summary"
DESCRIPTION = """\
Fit every SCENE (as `granjax fit` does) and write DIR/<folder>/ for each (result.json, CSV curves,
plots) and DIR/summary.csv: one row per scene with columns scene (the path as given), status (ok,
bad_input, fit_failed, internal_error), message (for ok the solver's message; else the error as
`granjax fit` prints it), chi2, and <name>, <name>_err for every parameter of any scene (empty
where a scene has no such parameter or no error bar).

Folder names: the scene's path as given, without .toml and with a file named scene.toml named by
its folder, each / replaced by __ (.. by up, characters other than letters, digits, '.', '_',
'-' by _); where two scenes get the same name, the later ones in the command line get -2, -3, ...
(fits/dem_shear_U0.1/scene.toml -> fits__dem_shear_U0.1).

Scheduling: with dask installed (pip install granjax[dask]) the scenes are tasks on a
dask.distributed cluster: a LocalCluster of --workers worker processes (default: one per CPU
core, at most one per scene), or the existing cluster at --scheduler ADDRESS (its workers must
see the scenes and DIR at the same paths and run the same granjax). Each worker imports JAX once
and reuses its compiled programs for the scenes it fits. Without dask the scenes are fitted one
after the other in this process (said on stderr).

DIR must be new, empty or an earlier fit-many output (it holds summary.csv and the marker
.granjax-fit-many); a scene's folder there is replaced whole, other files are never touched.
summary.csv is written at the end, atomically.

Exit codes: 0 every scene ok; 2 some scene had bad input and none failed otherwise (or DIR or
the arguments are unusable); 1 some scene's fit failed or hit an internal error; 130
interrupted (Ctrl-C: the cluster is stopped, the folders of finished scenes are kept, no
summary.csv is written).
"""


def add_parser(sub):
    """Add the ``fit-many`` subcommand to the CLI's subparsers (no heavy imports)."""
    import argparse

    p = sub.add_parser("fit-many", help=HELP, description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenes", metavar="SCENE", nargs="+", help="scene files (TOML)")
    p.add_argument("--out", metavar="DIR", required=True,
                   help="output folder: new, empty or an earlier fit-many output")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="address of a running dask scheduler (e.g. tcp://host:8786)")
    where.add_argument("--workers", metavar="N", type=int,
                       help="worker processes of the local cluster (default: one per core, at "
                            "most one per scene)")
    p.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    bars = p.add_mutually_exclusive_group()
    bars.add_argument("--progress", action="store_true", default=None,
                      help="show the progress bar (default: only on a terminal)")
    bars.add_argument("--no-progress", dest="progress", action="store_false",
                      help="no progress bar")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    return p


# ------------------------------------------------------------------------------ folder names


def folder_name(scene: str) -> str:
    """The readable folder name of one scene path (see :data:`DESCRIPTION`; not yet unique)."""
    parts = [part for part in re.split(r"[\\/]+", os.path.normpath(scene)) if part not in ("", ".")]
    if parts and parts[-1].lower().endswith(".toml"):
        parts[-1] = parts[-1][:-5]
    if len(parts) > 1 and parts[-1] == "scene":
        parts.pop()
    parts = ["up" if part == ".." else re.sub(r"[^A-Za-z0-9._-]", "_", part) for part in parts]
    return "__".join(parts) or "scene"


def folder_names(scenes) -> list[str]:
    """One folder name per scene, unique (``-2``, ``-3``, ... in order) and never a name that
    fit-many itself uses in DIR."""
    taken = {SUMMARY, MARKER}
    names = []
    for scene in scenes:
        base = folder_name(scene)
        name, k = base, 1
        while name in taken or name.startswith("."):
            k += 1
            name = f"{base.lstrip('.') or 'scene'}-{k}"
        taken.add(name)
        names.append(name)
    return names


# ------------------------------------------------------------------------------ the output folder


def _bad(message):
    from ._errors import DataError

    return DataError(message)


def prepare_out(out: Path, names) -> set:
    """Check that ``out`` may be written (new, empty or an earlier fit-many output whose scene
    folders we may replace), create it and record ``names`` in its marker; returns the folders
    the marker lists."""
    if out.exists() and not out.is_dir():
        raise _bad(f"fit-many: --out {out} is a file, not a folder; choose a new folder")
    marker = out / MARKER
    written = set()
    if out.is_dir() and any(out.iterdir()):
        if not marker.is_file():
            raise _bad(f"fit-many: --out {out} is not empty and holds no earlier fit-many "
                       f"output (no {MARKER} marker); choose a new or empty folder, so that no "
                       "file granjax did not write is replaced")
        try:
            meta = json.loads(marker.read_text(encoding="utf-8"))
            written = set(meta["folders"])
            if meta.get("format") != MARKER_FORMAT:
                raise ValueError(meta.get("format"))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise _bad(f"fit-many: the marker {marker} is not one fit-many wrote ({exc}); "
                       "choose a new or empty folder") from None
        clash = sorted(n for n in names if (out / n).exists() and n not in written)
        if clash:
            raise _bad(f"fit-many: {out} already holds {', '.join(clash)}, which fit-many did "
                       "not write; choose a new or empty folder, or move them away")
    out.mkdir(parents=True, exist_ok=True)
    written |= set(names)
    _write_atomically(marker, json.dumps({"format": MARKER_FORMAT, "folders": sorted(written)},
                                         indent=1) + "\n")
    return written


def _write_atomically(path: Path, text: str) -> None:
    """``path`` replaced by ``text`` at once: a temporary file beside it (created new, with the
    usual permissions), then ``os.replace``."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "x", encoding="utf-8", newline="") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


# ------------------------------------------------------------------------------ one scene (worker)


def _one_line(text) -> str:
    return " ".join(str(text).split())


def fit_one(scene: str, folder: str, plots: bool = True) -> dict:
    """Fit one scene and write its folder (in whatever process runs it); never raises for the
    scene's own errors. Returns ``{"status", "message", "chi2", "parameters": {name: (value,
    stderr)}}``, the status and message as ``granjax fit`` would report them."""
    from ._errors import DataError, GranjaxError, ParameterError

    try:
        from . import fit_scene

        result = fit_scene(scene, progress=False)
        figures = None
        if plots:
            from .plot import write_scene_plots as figures
        result.write(folder, figures=figures)
        d = result.to_dict()
        # a fit that did not converge is written (as by granjax fit) and recorded as failed
        failed = result.failed
        return {"status": "fit_failed" if failed else "ok",
                "message": _one_line(result.failure() if failed else d["statistics"].get("message") or ""),
                "chi2": d["statistics"].get("chi2"),
                "parameters": {k: (p.get("value"), p.get("stderr"))
                               for k, p in d["parameters"].items()}}
    except (DataError, ParameterError) as exc:
        return _failed("bad_input", _one_line(exc))
    except GranjaxError as exc:
        return _failed("fit_failed", _one_line(exc))
    except Exception as exc:  # noqa: BLE001  (recorded, the other scenes go on)
        return _failed("internal_error", f"internal error ({type(exc).__name__}: "
                       f"{_one_line(exc)}); this is a bug, rerun `granjax fit {scene}` with "
                       "GRANJAX_DEBUG=1 for the traceback")


def _failed(status, message):
    return {"status": status, "message": message, "chi2": None, "parameters": {}}


# ------------------------------------------------------------------------------ the summary


def _cell(x) -> str:
    if x is None:
        return ""
    if isinstance(x, float):
        return repr(x) if x == x else ""
    return str(x)


def summary_text(scenes, rows) -> str:
    """summary.csv: one row per scene in command-line order; floats as Python's shortest
    round-trip repr (read back bit for bit), empty where there is no value."""
    names = []
    for row in rows:
        names += [k for k in row["parameters"] if k not in names]
    header = list(COLUMNS) + [c for k in names for c in (k, f"{k}_err")]
    lines = [header]
    for scene, row in zip(scenes, rows):
        cells = [scene, row["status"], row["message"], _cell(row["chi2"])]
        for k in names:
            value, err = row["parameters"].get(k, (None, None))
            cells += [_cell(value), _cell(err)]
        lines.append(cells)
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(lines)
    return buf.getvalue()


def exit_code(rows) -> int:
    codes = {STATUS_EXIT[r["status"]] for r in rows}
    return 1 if 1 in codes else (2 if 2 in codes else 0)


# ------------------------------------------------------------------------------ running


def _default_workers(n_scenes: int) -> int:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, n_scenes))


def _progress(total, show):
    from tqdm import tqdm

    if show is None:
        show = sys.stderr.isatty()
    return tqdm(total=total, disable=not show, file=sys.stderr, unit="scene", desc="fit-many")


def _run_in_process(jobs, plots, progress, done):
    with _progress(len(jobs), progress) as bar:
        for i, (scene, folder) in enumerate(jobs):
            done[i] = fit_one(scene, folder, plots)
            bar.update()


def _outcome(future) -> dict:
    """A finished task's summary row; a task that died with its worker is an internal error."""
    try:
        return future.result()
    except Exception as exc:  # noqa: BLE001  (KilledWorker and the like)
        return _failed("internal_error", "internal error (the worker fitting it was lost: "
                       f"{type(exc).__name__}: {_one_line(exc)})")


@contextlib.contextmanager
def _sigint_deferred():
    """Ctrl-C (SIGINT) ignored while the cluster starts, then only flagged.

    Yields ``(stop, started)``. Until ``started()`` SIGINT is ignored: the processes a local
    cluster spawns then inherit it ignored, so a terminal's Ctrl-C (sent to the whole process
    group) never reaches the workers, and none lands inside the cluster's start (a Ctrl-C in
    those seconds is lost; the next one counts). After ``started()`` it only sets the Event
    ``stop``, and the caller stops at its next safe point, never inside tornado's internals.
    Outside the main thread: a plain Event, and Ctrl-C as usual."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop, lambda: None
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield stop, lambda: signal.signal(signal.SIGINT, lambda signum, frame: stop.set())
    finally:
        signal.signal(signal.SIGINT, previous)


def _run_on_dask(jobs, plots, progress, done, scheduler, workers):
    import logging

    import dask
    from distributed import Client, LocalCluster, as_completed

    cluster = client = None
    with _sigint_deferred() as (stop, started):
        try:
            if scheduler is None:
                # without dask's statistical profiler in the workers: it walks every thread's
                # stack 100 times a second (for a dashboard this cluster does not have), and a
                # worker tracing and lowering granjax's programs holds the GIL; two cold scenes
                # over 1 worker took 13.1-14.5 s instead of 14.8-16.2 s (3 pairs)
                with dask.config.set({"distributed.worker.profile.enabled": False}):
                    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                           dashboard_address=None, silence_logs=logging.CRITICAL)
                client = Client(cluster)
            else:
                try:
                    client = Client(scheduler, timeout=SCHEDULER_TIMEOUT)
                except (OSError, TimeoutError, ValueError) as exc:
                    raise _bad(f"fit-many: cannot reach the dask scheduler at {scheduler} "
                               f"({_one_line(exc) or type(exc).__name__})") from None
            started()
            futures = {client.submit(fit_one, scene, folder, plots, pure=False,
                                     key=f"granjax-fit-{i}-{uuid.uuid4().hex[:8]}"): i
                       for i, (scene, folder) in enumerate(jobs)}
            finished = as_completed(futures)
            with _progress(len(jobs), progress) as bar:
                while not stop.is_set() and finished.count():
                    if not finished.has_ready():
                        stop.wait(0.2)
                        continue
                    for future in finished.next_batch(block=False):
                        done[futures[future]] = _outcome(future)
                        bar.update()
            if stop.is_set():
                client.cancel(list(futures))
                raise KeyboardInterrupt
        finally:
            for part in (client, cluster):
                if part is not None:
                    with contextlib.suppress(Exception):
                        part.close(timeout=10)


def fit_many(scenes, out, *, scheduler=None, workers=None, plots=True, progress=None,
             say=print) -> int:
    """Fit ``scenes`` into folder ``out`` (see the module docstring); returns the exit code.

    Raises :class:`granjax.DataError` where ``out`` or the arguments are unusable (before any
    scene is fitted), and KeyboardInterrupt as it comes (the cluster stopped, no summary
    written)."""
    scenes = [str(s) for s in scenes]
    if not scenes:
        raise _bad("fit-many: no scene files given")
    if workers is not None and workers < 1:
        raise _bad(f"fit-many: --workers must be at least 1, got {workers}")
    out = Path(out).resolve()
    names = folder_names(scenes)
    prepare_out(out, names)
    jobs = [(str(Path(s).resolve()), str(out / n)) for s, n in zip(scenes, names)]
    try:
        import distributed  # noqa: F401
    except ImportError:
        if scheduler is not None:
            raise _bad("fit-many: --scheduler needs dask.distributed (pip install "
                       "granjax[dask])") from None
        print(f"granjax: dask is not installed (pip install granjax[dask]): fitting the "
              f"{len(scenes)} scene(s) one after the other in this process", file=sys.stderr)
        distributed = None
    done = [None] * len(jobs)
    try:
        if distributed is None:
            _run_in_process(jobs, plots, progress, done)
        else:
            _run_on_dask(jobs, plots, progress, done, scheduler,
                         workers or _default_workers(len(jobs)))
    except KeyboardInterrupt:
        raise _Interrupted(sum(r is not None for r in done), len(jobs), out) from None
    _write_atomically(out / SUMMARY, summary_text(scenes, done))
    counts = {s: sum(r["status"] == s for r in done) for s in STATUS_EXIT}
    say(f"granjax: {len(scenes)} scene(s): "
        + ", ".join(f"{n} {s}" for s, n in counts.items() if n) + f"; wrote {out / SUMMARY}")
    return exit_code(done)


class _Interrupted(KeyboardInterrupt):
    def __init__(self, finished, total, out):
        super().__init__(f"granjax: interrupted: {finished} of {total} scene(s) finished in "
                         f"{out}, no {SUMMARY} written")


def main(args) -> int:
    """The ``fit-many`` subcommand on parsed CLI arguments; returns the exit code. Bad arguments
    raise :class:`granjax.DataError` (the CLI prints it, exit 2); Ctrl-C returns 130 after one
    line on stderr."""
    say = (lambda text: None) if args.quiet else print
    try:
        return fit_many(args.scenes, args.out, scheduler=args.scheduler, workers=args.workers,
                        plots=not args.no_plots, progress=False if args.quiet else args.progress,
                        say=say)
    except KeyboardInterrupt as exc:
        print(str(exc) if isinstance(exc, _Interrupted) else "granjax: interrupted",
              file=sys.stderr)
        return 130
