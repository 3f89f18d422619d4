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
import shutil
import signal
import sys
import threading
import uuid
from pathlib import Path

from ._text import safe

__all__ = ["COLUMNS", "MARKER", "STOP_SIGNALS", "SUMMARY", "add_parser", "fit_one", "fit_many",
           "folder_names", "main", "worker_count"]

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
core; never more than one per scene), or the existing cluster at --scheduler ADDRESS (its
workers must see the scenes and DIR at the same paths and run the same granjax). Each worker
imports JAX once and reuses its compiled programs for the scenes it fits. Without dask the scenes
are fitted one after the other in this process (said on stderr).

DIR must be new, empty or an earlier fit-many output (it holds summary.csv and the marker
.granjax-fit-many); a scene's folder there is replaced whole, other files are never touched.
summary.csv is written at the end, atomically.

Exit codes: 0 every scene ok; 2 some scene had bad input and none failed otherwise (or DIR or
the arguments are unusable); 1 some scene's fit failed or hit an internal error; 128 + N on
signal N: 130 Ctrl-C (SIGINT), 143 SIGTERM, 129 SIGHUP (one line on stderr; the cluster is
stopped, the folders of finished scenes are kept, no summary.csv is written).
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
                       help="worker processes of the local cluster (default: one per core; at "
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

#: the signals that stop a run as Ctrl-C does (exit 128 + the signal's number)
STOP_SIGNALS = tuple(s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP"))
                     if s is not None)


def worker_count(workers, n_scenes: int) -> int:
    """The local cluster's worker processes: ``workers`` (``--workers``; default one per core),
    never more than the scenes."""
    if workers is None:
        try:
            workers = len(os.sched_getaffinity(0))
        except AttributeError:  # not on Linux
            workers = os.cpu_count() or 1
    return max(1, min(workers, n_scenes))


def _progress(total, show):
    from tqdm import tqdm

    if show is None:
        show = sys.stderr.isatty()
    return tqdm(total=total, disable=not show, file=sys.stderr, unit="scene", desc="fit-many")


def _run_in_process(jobs, plots, progress, done, guard=None):
    """The scenes one after the other in this process. A stop signal raises where it lands; one
    whose exception was swallowed (raised inside a callback that ignores exceptions, such as a
    garbage-collector callback of JAX) stops the run at the next scene."""
    with _progress(len(jobs), progress) as bar:
        for i, (scene, folder) in enumerate(jobs):
            if guard is not None and guard.signum is not None:
                raise _Stop(guard.signum)
            done[i] = fit_one(scene, folder, plots)
            bar.update()
    if guard is not None and guard.signum is not None:
        raise _Stop(guard.signum)


def _outcome(future) -> dict:
    """A finished task's summary row; a task that died with its worker is an internal error."""
    try:
        return future.result()
    except Exception as exc:  # noqa: BLE001  (KilledWorker and the like)
        return _failed("internal_error", "internal error (the worker fitting it was lost: "
                       f"{type(exc).__name__}: {_one_line(exc)})")


class _Stop(KeyboardInterrupt):
    """A run stopped by the stop signal ``signum`` (SIGINT, SIGTERM or SIGHUP)."""

    def __init__(self, signum):
        super().__init__(int(signum))
        self.signum = int(signum)


class _Guard:
    """What :func:`_stop_signals` yields: ``stop`` (an Event), ``signum`` (the first stop signal,
    or None), ``active`` (whether a signal can set them), ``started(raising=False)`` and the
    attribute ``raising``."""

    def __init__(self, active):
        self.stop = threading.Event()
        self.signum = None
        self.raising = False
        self.active = active
        self.signals = ()  # the signals it handles
        self._started = not active

    def _handler(self, signum, frame):
        if self.signum is None:
            self.signum = int(signum)
        self.stop.set()
        if self.raising:
            raise _Stop(signum)

    def poll(self) -> bool:
        """Whether a stop signal came, one held back so far included."""
        if self.signals and not self._started and not self.stop.is_set():
            with contextlib.suppress(AttributeError, OSError):  # sigtimedwait: not on macOS
                info = signal.sigtimedwait(self.signals, 0)
                if info is not None:
                    self._handler(info.si_signo, None)
        return self.stop.is_set()

    def started(self, raising=False):
        """The processes are started: the signals unblocked in this thread; with ``raising`` a
        stop signal raises :class:`_Stop` from now on (at once for one that came already)."""
        if not self._started:
            self._started = True
            signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
        self.raising = raising
        if raising and self.signum is not None:
            raise _Stop(self.signum)


@contextlib.contextmanager
def _stop_signals():
    """SIGINT, SIGTERM and SIGHUP only flagged, and blocked in this thread until the cluster is
    up.

    Yields a :class:`_Guard`. A stop signal sets the Event ``guard.stop`` and records
    ``guard.signum``, and the caller stops at its next safe point, never inside tornado's
    internals; after ``guard.started(raising=True)`` it also raises :class:`_Stop` where it lands
    (the run in this process, as Ctrl-C raises KeyboardInterrupt). Until ``guard.started()`` the
    signals are also blocked in this thread, so in every thread it starts (the cluster's) and in
    every process those spawn (the workers, multiprocessing's resource tracker: see
    :func:`_resource_tracker_now`): a signal sent to the whole process group (a terminal's
    Ctrl-C or hang-up, ``kill -TERM -PGID``) never reaches them, and this process stops them in
    order. A signal is never lost: one that comes while the cluster starts is handled (by a
    thread that does not block it, or at ``started()``) and stops the run once it is up. A SIGHUP
    this process was started with ignored (``nohup``) stays ignored; SIGINT and SIGTERM are
    always handled (a test runner's or a shell's ``&`` ignores SIGINT in its children, and a
    Ctrl-C or ``kill -INT`` meant for this run must still stop it cleanly). Outside the
    main thread: a guard no signal sets, and the signals as they are."""
    main = threading.current_thread() is threading.main_thread()
    if not (main and STOP_SIGNALS and hasattr(signal, "pthread_sigmask")):
        yield _Guard(active=False)
        return
    guard = _Guard(active=True)
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    previous = {}
    hook = sys.unraisablehook

    def quiet_stop(unraisable):
        # a _Stop raised where Python cannot propagate it (JAX's garbage-collector callback:
        # "Exception ignored in _xla_gc_callback" with a traceback on stderr): the guard has
        # recorded it already, and the run stops at its next check; nothing to print
        if not isinstance(unraisable.exc_value, _Stop):
            hook(unraisable)

    sys.unraisablehook = quiet_stop
    try:
        for s in STOP_SIGNALS:
            if s != getattr(signal, "SIGHUP", None) or signal.getsignal(s) != signal.SIG_IGN:
                previous[s] = signal.signal(s, guard._handler)
        guard.signals = tuple(previous)
        yield guard
    finally:
        guard.raising = False
        signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        if guard.signum is not None:  # a repeated signal is the same stop: dropped
            for s in previous:
                signal.signal(s, signal.SIG_IGN)
        for s, handler in previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        sys.unraisablehook = hook


def _resource_tracker_now():
    """Start multiprocessing's resource tracker now, from this thread (where the stop signals are
    blocked: the tracker inherits that, and ignores SIGINT and SIGTERM itself). Started from the
    cluster's thread, ``ensure_running`` would unblock SIGINT and SIGTERM there, and the worker
    processes that thread starts would die of a signal sent to the process group."""
    try:
        from multiprocessing import resource_tracker

        resource_tracker.ensure_running()
    except Exception:  # noqa: BLE001  (no semaphores on this platform: nothing to track)
        pass
    finally:
        signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)  # ensure_running unblocks two


def _identity(path):
    """``(device, inode)`` of ``path``, None where absent: a scene folder swapped in by this run
    is a new inode."""
    try:
        st = os.lstat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _temporaries(out: Path, names) -> set:
    """The temporary folders a scene folder of ``names`` is written in before it is swapped in
    (``.<name>.granjax-tmp-*``, see granjax/scene/_output.py), as they are now in ``out``."""
    prefixes = tuple(f".{n}.granjax-tmp-" for n in names)
    try:
        return {e for e in os.listdir(out) if e.startswith(prefixes)}
    except OSError:
        return set()


@contextlib.contextmanager
def _commits_held(out: Path):
    """No scene folder is swapped into ``out`` while this is held: the lock a scene's writer takes
    around its renames (``flock`` on the folder ``out``); waits for a swap in progress."""
    import fcntl

    try:
        fd = os.open(out, os.O_RDONLY)
    except OSError:
        yield
        return
    try:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _kill_workers(cluster, before) -> list:
    """Kill the local cluster's worker processes now, their nannies told first not to restart
    them (what a cluster's close tells them); returns them (``multiprocessing.Process``). The
    workers are this process's children that did not exist before the cluster
    (``multiprocessing.active_children``, minus ``before``), so no other child of a calling
    program is ever touched. A worker's close would wait seconds for the fit it runs, whose
    folder is not to be written."""
    import multiprocessing

    for nanny in list(getattr(cluster, "workers", {}).values()):
        with contextlib.suppress(Exception):
            nanny.close_gracefully()
    procs = [p for p in multiprocessing.active_children() if p not in before]
    for proc in procs:
        with contextlib.suppress(Exception):
            proc.kill()
    return procs


def _join_workers(procs) -> None:
    """Make sure the worker processes are gone after the cluster's close (which joins them; here
    for one that timed out)."""
    for proc in procs:
        with contextlib.suppress(Exception):
            if proc.is_alive():
                proc.kill()
            proc.join(5)


def _run_on_dask(jobs, plots, progress, done, scheduler, workers, guard, out):
    """The scenes as tasks on a local cluster (``scheduler`` None) or the cluster at
    ``scheduler``. On a stop signal (``guard``) the tasks are cancelled and the local cluster's
    workers stopped while no scene folder can be swapped in; the temporary folders of the scenes
    they were writing are removed."""
    import logging
    import multiprocessing

    import dask
    from distributed import Client, LocalCluster, as_completed

    cluster = client = None
    children: set = set()
    futures = {}
    # dask's loggers quiet until the cluster is closed whole: a LocalCluster's close restores
    # their levels first, and the scheduler's comms to the stopped workers then log closed
    # connections, with tracebacks, on stderr
    quiet = logging.getLogger("distributed")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)
    names = [Path(folder).name for _, folder in jobs]
    earlier = _temporaries(out, names)
    try:
        if guard.poll():  # a stop came before the cluster starts: none is started
            raise _Stop(guard.signum)
        if scheduler is None and guard.active:
            _resource_tracker_now()
            # without dask's statistical profiler in the workers: it walks every thread's
            # stack 100 times a second (for a dashboard this cluster does not have), and a
            # worker tracing and lowering granjax's programs holds the GIL (benchmarks/DESIGN.md,
            # "Dask workers without the profiler"); no dashboard,
            # and the scheduler's HTTP server (started all the same) on a free port of this
            # host, not on 8787, where another cluster's dashboard would make it warn on stderr
            children = set(multiprocessing.active_children())
            with dask.config.set({"distributed.worker.profile.enabled": False}):
                cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                       dashboard_address=None, silence_logs=logging.CRITICAL,
                                       scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout=SCHEDULER_TIMEOUT)
            except (OSError, TimeoutError, ValueError) as exc:
                raise _bad(f"fit-many: cannot reach the dask scheduler at {scheduler} "
                           f"({_one_line(exc) or type(exc).__name__})") from None
        guard.started()
        futures = {client.submit(fit_one, scene, folder, plots, pure=False,
                                 key=f"granjax-fit-{i}-{uuid.uuid4().hex[:8]}"): i
                   for i, (scene, folder) in enumerate(jobs)}
        finished = as_completed(futures)
        with _progress(len(jobs), progress) as bar:
            while not guard.stop.is_set() and finished.count():
                if not finished.has_ready():
                    guard.stop.wait(0.2)
                    continue
                for future in finished.next_batch(block=False):
                    done[futures[future]] = _outcome(future)
                    bar.update()
    finally:
        guard.started()  # a signal held back through a start that failed counts too
        stopped = guard.signum is not None
        local = stopped and cluster is not None
        with _commits_held(out) if local else contextlib.nullcontext():
            if stopped and client is not None and futures:
                with contextlib.suppress(Exception):
                    client.cancel(list(futures))
            procs = _kill_workers(cluster, children) if local else []
            for part in (client, cluster):
                if part is not None:
                    with contextlib.suppress(Exception):
                        part.close(timeout=10)
            if local:
                _join_workers(procs)
                for name in _temporaries(out, names) - earlier:
                    shutil.rmtree(out / name, ignore_errors=True)
        quiet.setLevel(level)
    if guard.signum is not None:
        raise _Stop(guard.signum)


def fit_many(scenes, out, *, scheduler=None, workers=None, plots=True, progress=None,
             say=print) -> int:
    """Fit ``scenes`` into folder ``out`` (see the module docstring); returns the exit code.

    Raises :class:`granjax.DataError` where ``out`` or the arguments are unusable (before any
    scene is fitted). Called in the main thread, SIGINT, SIGTERM and SIGHUP stop the run alike:
    the cluster is stopped, the folders of the scenes finished are kept, no summary is written,
    and a KeyboardInterrupt whose ``signum`` is the signal's number and whose text is the line
    to print is raised. The local cluster has at most one worker per scene."""
    scenes = [str(s) for s in scenes]
    if not scenes:
        raise _bad("fit-many: no scene files given")
    if workers is not None and workers < 1:
        raise _bad(f"fit-many: --workers must be at least 1, got {workers}")
    out = Path(out).resolve()
    names = folder_names(scenes)
    jobs = [(str(Path(s).resolve()), str(out / n)) for s, n in zip(scenes, names)]
    done = [None] * len(jobs)
    with _stop_signals() as guard:
        prepare_out(out, names)
        before = [_identity(folder) for _, folder in jobs]
        try:
            try:
                import distributed  # noqa: F401
            except ImportError:
                if scheduler is not None:
                    raise _bad("fit-many: --scheduler needs dask.distributed (pip install "
                               "granjax[dask])") from None
                print(f"granjax: dask is not installed (pip install granjax[dask]): fitting the "
                      f"{len(scenes)} scene(s) one after the other in this process",
                      file=sys.stderr)
                distributed = None
            if distributed is None:
                guard.started(raising=True)  # raised where it lands, as Ctrl-C's KeyboardInterrupt
                _run_in_process(jobs, plots, progress, done, guard)
                guard.raising = False
            else:
                _run_on_dask(jobs, plots, progress, done, scheduler,
                             worker_count(workers, len(jobs)), guard, out)
        except KeyboardInterrupt as exc:
            guard.raising = False
            # finished: a row came back, or its folder was swapped in (its row was on the way)
            finished = sum(row is not None or _identity(folder) not in (None, old)
                           for row, (_, folder), old in zip(done, jobs, before))
            raise _Interrupted(finished, len(jobs), out,
                               getattr(exc, "signum", signal.SIGINT)) from None
        _write_atomically(out / SUMMARY, summary_text(scenes, done))
    counts = {s: sum(r["status"] == s for r in done) for s in STATUS_EXIT}
    say(f"granjax: {len(scenes)} scene(s): "
        + ", ".join(f"{n} {s}" for s, n in counts.items() if n) + f"; wrote {safe(out / SUMMARY, 400)}")
    return exit_code(done)


class _Interrupted(KeyboardInterrupt):
    """The run stopped by signal ``signum``; the text is the line ``granjax fit-many`` prints."""

    def __init__(self, finished, total, out, signum=signal.SIGINT):
        self.signum = int(signum)
        self.finished, self.total = finished, total
        how = "" if self.signum == signal.SIGINT else f" ({signal.Signals(self.signum).name})"
        super().__init__(f"granjax: interrupted{how}: {finished} of {total} scene(s) finished "
                         f"in {safe(out, 400)}, no {SUMMARY} written")


def main(args) -> int:
    """The ``fit-many`` subcommand on parsed CLI arguments; returns the exit code. Bad arguments
    raise :class:`granjax.DataError` (the CLI prints it, exit 2); SIGINT (Ctrl-C), SIGTERM and
    SIGHUP return 128 + the signal's number (130, 143, 129) after one line on stderr."""
    say = (lambda text: None) if args.quiet else print
    try:
        return fit_many(args.scenes, args.out, scheduler=args.scheduler, workers=args.workers,
                        plots=not args.no_plots, progress=False if args.quiet else args.progress,
                        say=say)
    except KeyboardInterrupt as exc:
        line = str(exc) if isinstance(exc, _Interrupted) else "granjax: interrupted"
        with contextlib.suppress(OSError):  # a hang-up may have taken the terminal
            print(line, file=sys.stderr, flush=True)
        return 128 + int(getattr(exc, "signum", signal.SIGINT))
