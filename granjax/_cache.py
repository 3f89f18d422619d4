"""Compiled programs kept on disk, so that a later process starts warm.

JAX compiles every fit the first time a process meets it; for the Levenberg-Marquardt core with
a scene's model that is seconds of tracing, lowering and XLA compilation. Two caches avoid it:

* granjax's own **program cache** (:class:`Program`): the scene layer's few jitted programs are
  compiled ahead of time (``jax.jit(...).lower(...).compile()``) and the executables serialised
  (``jax.experimental.serialize_executable``) under ``<cache dir>/programs``, keyed by the
  program, its static configuration, the argument shapes and dtypes, the versions of granjax,
  JAX and jaxlib, a fingerprint of granjax's source files and the processor. A later process
  loads the executable directly: no tracing, no lowering, no compilation. It is on by default
  (it changes no JAX setting).
* JAX's **persistent compilation cache** for everything else (``granjax.fit.least_squares``
  called from your own code): :func:`enable_compilation_cache` switches it on in the same
  folder; the ``granjax`` command line and ``python -m granjax.demo`` do.

Where: ``$GRANJAX_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/granjax`` (default
``~/.cache/granjax``). ``GRANJAX_CACHE_DIR=off`` (or ``0``/``none``/empty) disables both. The
cache is safe to delete at any time; an entry that cannot be read is compiled again.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import pickle
import platform
import tempfile
import threading
from pathlib import Path

__all__ = ["Program", "cache_dir", "enable_compilation_cache", "compile_stats", "trim_compiled"]

_OFF = {"", "0", "off", "none", "false", "no"}
_enabled: Path | None = None
_lock = threading.Lock()
_memory: dict = {}
#: loads and compiles started by :meth:`Program.prefetch`: program id -> Future of the executable
#: (None where a load failed)
_pending: dict = {}
_workers: dict = {}  # kind of job ("load", "compile") -> the background threads it runs on


def _worker(kind: str):
    """The background threads for ``kind`` (created on first use; the caller holds ``_lock``):
    two, so that two programs prefetched one after the other (a fit's solver and its post-fit
    quantities) load, or compile, at the same time."""
    if kind not in _workers:
        from concurrent.futures import ThreadPoolExecutor

        _workers[kind] = ThreadPoolExecutor(2, thread_name_prefix=f"granjax-{kind}")
    return _workers[kind]


#: counts of program loads: ``compiled`` in this process, ``loaded`` from disk, ``reused`` in memory;
#: ``programs``: name, compile seconds (trace, lowering, XLA), executable bytes and the start and
#: end (``time.time()``; two may overlap, see :meth:`Program.prefetch`) of each compiled one.
#: With ``GRANJAX_COMPILE_STATS=FILE`` they are written to FILE as JSON after each compile.
compile_stats = {"compiled": 0, "loaded": 0, "reused": 0, "compile_s": 0.0, "programs": []}


#: ids of the executables loaded from disk (kept alive by ``_memory``)
_from_disk: set = set()


def _map_limit() -> int:
    try:
        return int(Path("/proc/sys/vm/max_map_count").read_text())
    except (OSError, ValueError):
        return 0  # not Linux: no such limit known


_MAP_LIMIT = _map_limit()
_after_trim = 0  # the map count the last trim left


def _map_count() -> int:
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def trim_compiled(fraction: float = 0.6) -> bool:
    """Drop the compiled programs held in memory when the process has used ``fraction`` of its
    memory-map budget; return whether it did.

    Why: every XLA CPU executable (jaxlib 0.10) keeps its machine code in about 18 separate memory
    mappings, and nothing frees an executable while a jit cache holds it. A long-lived process
    that compiles a few thousand programs (a notebook fitting scenes of many shapes, a test
    suite) reaches Linux's ``vm.max_map_count`` (65,530 by default); the next ``mmap`` inside
    XLA fails and the process dies with SIGSEGV in compilation or in ``deserialize_executable``.
    Dropping granjax's programs and JAX's caches (``jax.clear_caches``) unmaps them; a later call
    compiles (or loads from disk) again. Called before every compile or load; no-op where the
    limit is unknown."""
    global _after_trim
    if not _MAP_LIMIT:
        return False
    # after a trim that left many maps (held by objects outside these caches), the next one
    # waits until a tenth of the budget more is used: no recompiling everything at every call
    if _map_count() < max(fraction * _MAP_LIMIT, _after_trim + 0.1 * _MAP_LIMIT):
        return False
    import gc

    import jax

    with _lock:
        _memory.clear()
        _from_disk.clear()
    jax.clear_caches()
    gc.collect()
    compile_stats["trimmed"] = compile_stats.get("trimmed", 0) + 1
    _after_trim = _map_count()
    return True


def _missing_kernel(exc) -> bool:
    text = str(exc)
    return "NOT_FOUND" in text and "not found" in text


def cache_dir() -> Path | None:
    """The cache folder (None: disabled)."""
    env = os.environ.get("GRANJAX_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "granjax"


def enable_compilation_cache() -> Path | None:
    """Turn on JAX's persistent compilation cache in ``cache_dir()/jax``; return it (or None).

    Every compiled program is cached (no minimum compile time or size). Failures to create the
    folder leave the cache off silently: caching is an optimisation, never an error.
    """
    global _enabled
    if _enabled is not None:
        return _enabled
    base = cache_dir()
    if base is None:
        return None
    path = base / "jax"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    import jax

    try:
        jax.config.update("jax_compilation_cache_dir", str(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    except (AttributeError, ValueError):
        return None
    _enabled = path
    return path


#: The sources traced into the compiled programs (the fit engine, the models, the scene kinds'
#: model classes and the driver): a changed line in any of them invalidates every program.
TRACED_SOURCES = ("fit/*.py", "couette.py", "incline.py", "_config.py", "_cache.py", "scene/_driver.py",
                  "scene/_couette.py", "scene/_incline.py", "scene/_spec.py", "scene/_shared_lambda.py")


def _source_fingerprint() -> str:
    """A hash of the granjax sources that end up in the compiled programs."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(q for pattern in TRACED_SOURCES for q in root.glob(pattern)):
        try:
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
        except OSError:
            pass
    return h.hexdigest()


def _cpu() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
        model = next((ln for ln in text.splitlines() if ln.startswith("model name")), "")
        flags = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
        return model + hashlib.sha256(flags.encode()).hexdigest()
    except OSError:
        return platform.processor()


_ENV: str | None = None


def _environment() -> str:
    global _ENV
    if _ENV is None:
        import jax
        import jaxlib

        from . import __version__

        # the device count and XLA's flags too: an executable is compiled for its process's
        # devices and flags (a crash once blamed on this was the memory-map budget, see
        # trim_compiled)
        _ENV = "|".join([__version__, jax.__version__, jaxlib.__version__, platform.machine(),
                         _cpu(), jax.default_backend(), str(jax.devices()[0].device_kind),
                         str(len(jax.devices())), os.environ.get("XLA_FLAGS", ""),
                         str(jax.config.jax_enable_x64), _source_fingerprint()])
    return _ENV


def _crashed_loading(path: Path) -> bool:
    """Whether a process died while loading ``path`` (its ``.loading-<pid>`` marker is left and
    that process is gone): the entry is then removed, so a native crash in jaxlib's
    deserialisation happens once per entry, not in every later process."""
    dead = False
    for marker in path.parent.glob(f"{path.name}.loading-*"):
        try:
            pid = int(marker.name.rsplit("-", 1)[1])
            os.kill(pid, 0)  # alive (another process loading it now): leave it
        except ProcessLookupError:
            dead = True
            try:
                marker.unlink()
            except OSError:
                pass
        except (ValueError, PermissionError, OSError):
            continue
    if dead:
        try:
            path.unlink()
        except OSError:
            pass
        compile_stats["broken"] = compile_stats.get("broken", 0) + 1
    return dead


def _signature(args) -> str:
    import jax

    leaves, treedef = jax.tree.flatten(args)
    return str(treedef) + ";" + ",".join(f"{getattr(x, 'dtype', type(x).__name__)}{getattr(x, 'shape', ())}"
                                        for x in leaves)


_fresh = [0, False]  # compilations in flight past JAX's cache; whether to switch it on after them
_fresh_lock = threading.Lock()
_stats_lock = threading.Lock()  # compile_stats' entries of a compile, and its report file


def _compile_fresh(lowered, options=None):
    """``lowered.compile(compiler_options=options)`` past JAX's persistent compilation cache.

    Why: an executable that JAX's cache served (deserialised from its folder) serialises, with
    jaxlib 0.10.2 on CPU, without its kernels. The entry written from it fails in the next
    process with NOT_FOUND "Function <kernel> not found"; that process compiles the program
    again, which JAX's cache serves again, and the broken entry is written again: every process
    recompiled (measured on fits/dem_shear_U0.1 from a notebook, where
    :func:`enable_compilation_cache` is on: 7 of 7 programs broken in every run, 25 s for the
    fit instead of 13 s). A fresh XLA compilation serialises whole. The cache is switched off
    and its state reset while any such compilation runs (JAX reads the setting once per
    process, so the reset is needed; two threads may compile at once, see
    :meth:`Program.prefetch`, and the last to finish switches it on again)."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    with _fresh_lock:
        if _fresh[0] == 0:
            _fresh[1] = bool(jax.config.jax_enable_compilation_cache
                             and jax.config.jax_compilation_cache_dir is not None)
            if _fresh[1]:
                jax.config.update("jax_enable_compilation_cache", False)
                cc.reset_cache()
        _fresh[0] += 1
    try:
        return lowered.compile(compiler_options=options)
    finally:
        with _fresh_lock:
            _fresh[0] -= 1
            if _fresh[0] == 0 and _fresh[1]:
                jax.config.update("jax_enable_compilation_cache", True)
                cc.reset_cache()


#: XLA options of a program compiled with ``quick_compile`` on a CPU: XLA:CPU's elemental kernel
#: emitters instead of its newer MLIR fusion emitters, which build an MLIR pipeline per kernel.
#: Measured with jaxlib 0.10.2 on this project's 2-core CPU, in one process, each program
#: compiled both ways (the 40-layer symmetric Couette benchmark scene; fits/dem_shear_U0.1):
#:
#: - compile CPU time: the solver 5.2 s instead of 7.3 s, its post program 1.2 s instead of 2.1 s;
#: - one call: the benchmark solver 0.95 ms instead of 1.30 ms; the single programs of
#:   fits/dem_shear_U0.1 0.78x-1.13x;
#: - but vmapped fits run up to 2.3x slower (fits/dem_shear_U0.1's bootstrap batches), so batched
#:   programs keep the default;
#: - values: the same bits for the benchmark scene and the Couette scenes; the incline scenes'
#:   elementary functions round differently (fitted values within 2e-11 relative, inside the
#:   solver's tolerance).
#:
#: The executables serialise whole: every bundled scene compiled this way loads and runs in a
#: later process (tests/test_cache.py checks one in a subprocess).
QUICK_COMPILE_CPU = {"xla_cpu_use_fusion_emitters": False}


_lapack_lock = threading.Lock()
_lapack_ready = False


def _initialize_lapack() -> None:
    """jaxlib's LAPACK kernels initialised (``jax._src.lax.linalg.initialize_lapack``), without
    importing the whole of ``scipy.linalg``.

    jaxlib's ``initialize`` takes the routines from the function tables of two extension modules,
    ``scipy.linalg.cython_blas`` and ``scipy.linalg.cython_lapack``; importing them runs
    ``scipy/linalg/__init__.py`` first, which imports the rest of ``scipy.linalg`` (0.15-0.19 s
    here, against 0.01 s for the two modules): a tenth of a warm ``granjax fit``, whose solver is
    the only user of LAPACK in it (``fit/_linalg.py``). So the two modules are imported under a
    stand-in package (the folder of ``scipy.linalg``, without running its ``__init__``), which is
    then removed with them: a later ``import scipy.linalg`` in the process imports everything
    as it would have (the modules are imported again, from the same shared library). The import
    system's global lock is held meanwhile, so no other thread's import can see the stand-in.
    Where anything of this fails, or ``scipy.linalg`` is imported already, it is the plain
    ``initialize_lapack``. (Own code: a start-up shortcut around jaxlib's choice of import.)"""
    global _lapack_ready
    if _lapack_ready:
        return
    from jax._src.lax.linalg import initialize_lapack

    with _lapack_lock:
        if not _lapack_ready:
            if not _initialize_lapack_alone(initialize_lapack):
                initialize_lapack()
            _lapack_ready = True


def _initialize_lapack_alone(initialize) -> bool:
    """``initialize()`` with ``scipy.linalg`` a stand-in (see :func:`_initialize_lapack`);
    whether it ran. Nothing is left of the stand-in either way."""
    import sys

    names = ("scipy.linalg", "scipy.linalg.cython_blas", "scipy.linalg.cython_lapack")
    if names[0] in sys.modules:
        return False
    try:
        import _imp
        import importlib.util
        import types

        # found (and scipy itself imported) before the lock: under it, only the two extension
        # modules are imported, which no other thread imports but through scipy.linalg (whose
        # own module in sys.modules makes this give up, below)
        spec = importlib.util.find_spec(names[0])
    except ImportError:
        return False
    if spec is None or not spec.submodule_search_locations:
        return False
    _imp.acquire_lock()  # re-entrant: this thread's own imports below go on
    try:
        if names[0] in sys.modules:
            return False
        stand_in = types.ModuleType(names[0])
        stand_in.__path__ = list(spec.submodule_search_locations)
        sys.modules[names[0]] = stand_in
        try:
            initialize()
            return True
        except Exception:  # noqa: BLE001 - the caller initialises the plain way
            return False
        finally:
            for name in names:
                sys.modules.pop(name, None)
    finally:
        _imp.release_lock()


_locations_lock = threading.RLock()


@contextlib.contextmanager
def _without_locations():
    """Lower granjax's programs without source locations (each operation's name stack and line).

    Why: the locations become every HLO instruction's metadata, which the serialised executable
    carries and a later process parses when it loads it: without them a batched solver's entry
    is 22 % smaller (2.50 MB against 3.20 MB for the 200-profile table of benchmarks/
    bench_startup.py) and loads 10 % faster, and a cold fit's lowering and compile are shorter
    (the fits' numbers are the same bit for bit: locations are debug information). JAX has no
    public switch for it: the lowering's own ``source_info_to_location`` is replaced, for
    granjax's lowerings only, under a lock (two lowerings at once must not restore each other's
    replacement), and left alone where this JAX has none of that name."""
    try:
        from jax._src.interpreters import mlir
        from jax._src.lib.mlir import ir

        original = mlir.source_info_to_location
    except (ImportError, AttributeError):
        yield
        return
    with _locations_lock:
        mlir.source_info_to_location = lambda *args, **kwargs: ir.Location.unknown()
        try:
            yield
        finally:
            mlir.source_info_to_location = original


class Program:
    """A function jitted and compiled once per argument signature, with the executable kept in
    memory and (where the cache is on) on disk.

    ``fn(*args)`` must be a pure function of its array arguments; ``key`` (hashable, with a
    stable ``repr``) names everything static that it closes over. Calls with arrays of the same
    shapes and dtypes reuse one executable; ``is_ready(*args)`` says whether a call would run
    without compiling (for progress messages). ``quick_compile``: a program that runs for
    milliseconds once or a few times per process (one fit, its post quantities), where the
    user waits for the compile, not the run: on a CPU it is compiled with
    :data:`QUICK_COMPILE_CPU`."""

    def __init__(self, name: str, fn, key, *, quick_compile: bool = False):
        self.name = name
        self.fn = fn
        self.key = key
        self.quick_compile = quick_compile

    @functools.cached_property
    def _options(self) -> dict | None:
        """XLA's compile options for this program (None: XLA's defaults); part of its id, so
        found once, not at every call."""
        if not self.quick_compile:
            return None
        import jax

        return QUICK_COMPILE_CPU if jax.default_backend() == "cpu" else None

    def _id(self, args) -> str:
        text = f"{self.name}|{self.key!r}|{_signature(args)}|{_environment()}|{self._options}"
        return hashlib.sha256(text.encode()).hexdigest()[:40]

    def _path(self, ident) -> Path | None:
        base = cache_dir()
        return None if base is None else base / "programs" / f"{self.name}-{ident}.bin"

    def is_ready(self, *args) -> bool:
        ident = self._id(args)
        if ident in _memory:
            return True
        path = self._path(ident)
        return path is not None and path.is_file()

    def prefetch(self, *args, compile: bool = False) -> None:
        """Start loading this program's executable for ``args`` (their shapes and dtypes) from
        disk in a background thread, so that the call that needs it later finds it loaded; with
        ``compile``, one that is not on disk is traced and lowered here and compiled by XLA in a
        background thread. Nothing happens where it is in memory already or on its way. (So an
        error in tracing the program is raised here, where it was to be raised by the call.)

        Why: a warm process spends a few tenths of a second in each load (parsing the program's
        HLO; fits/dem_shear_U0.1 loads seven, 3.4 s), and the scene layer knows which programs
        it will call before it calls them: loaded on the other core while the fits run, the time
        is hidden. A cold process compiles a fit's solver and its post-fit quantities at once:
        XLA's compilation releases the GIL. (Own code: standard-library worker threads for each
        kind of job are all it takes.)"""
        ident = self._id(args)
        path = self._path(ident)
        with _lock:
            if ident in _memory or ident in _pending:
                return
            if path is not None and path.is_file():
                _pending[ident] = _worker("load").submit(self._load, path)
                return
            if not compile:
                return
        # traced and lowered here, under the GIL as it would be in any thread, so that programs
        # prefetched in turn reach XLA in that order (see fit_one in scene/_driver.py: the
        # short one first, whose XLA compile then overlaps the next one's tracing); only XLA's
        # compile, which releases the GIL, runs in the background
        lowered = self._lower(args)
        with _lock:
            if ident not in _memory and ident not in _pending:
                _pending[ident] = _worker("compile").submit(self._compile, args, path, lowered)

    def executable(self, *args):
        ident = self._id(args)
        if ident not in _memory:
            trim_compiled()
        with _lock:
            pending = _pending.get(ident)
        if pending is not None:  # every thread that needs it waits for the one load (or compile)
            try:
                exe = pending.result()  # a load that cannot load gives None
            except Exception:  # noqa: BLE001 - a failed background compile is done again here
                exe = None
            with _lock:
                if _pending.get(ident) is pending:
                    del _pending[ident]
                    if exe is not None:
                        _memory.setdefault(ident, exe)
        with _lock:
            exe = _memory.get(ident)
            if exe is not None:
                compile_stats["reused"] += 1
                return exe
            path = self._path(ident)
            exe = self._load(path)
            if exe is None:
                exe = self._compile(args, path)
            _memory[ident] = exe
            return exe

    def __call__(self, *args):
        exe = self.executable(*args)
        if id(exe) not in _from_disk:
            return exe(*args)
        try:
            # a loaded program's call is waited for: its failure (below) surfaces only when the
            # result is read, which is outside this method under asynchronous dispatch
            import jax

            return jax.block_until_ready(exe(*args))  # every call: a kernel may sit in a branch
        except Exception as exc:  # noqa: BLE001 - only a loaded program's missing kernel is handled
            if not _missing_kernel(exc):
                raise
        # jaxlib 0.10's CPU executables can be serialised without some of their kernels (one
        # cause found and avoided: an executable JAX's persistent cache served, see
        # _compile_fresh): calling such an entry fails with NOT_FOUND "Function <kernel> not
        # found" (the call did nothing). The entry is dropped and the program compiled here
        # (the functions are pure: calling again is safe).
        ident = self._id(args)
        path = self._path(ident)
        with _lock:
            current = _memory.get(ident)
            if current is not None and current is not exe:
                exe = current  # another thread (the chunks of a batch) compiled it already
            else:
                _memory.pop(ident, None)
                if path is not None:
                    try:
                        path.unlink()
                    except OSError:
                        pass
                compile_stats["broken"] = compile_stats.get("broken", 0) + 1
                exe = _memory[ident] = self._compile(args, path)
        return exe(*args)

    @staticmethod
    def _load(path):
        if path is None or not path.is_file():
            return None
        if _crashed_loading(path):
            return None  # compiled again (and written anew) by the caller
        marker = path.with_name(f"{path.name}.loading-{os.getpid()}")
        try:
            from jax.experimental import serialize_executable

            marker.touch()
            with open(path, "rb") as f:
                blob, in_tree, out_tree, needs_lapack = pickle.load(f)
            if needs_lapack:  # LAPACK kernels find their routines only once initialised
                _initialize_lapack()
            exe = serialize_executable.deserialize_and_load(blob, in_tree, out_tree)
        except Exception:  # noqa: BLE001 - a stale or corrupt entry is compiled again
            return None
        finally:
            try:
                marker.unlink()
            except OSError:
                pass
        compile_stats["loaded"] += 1
        _from_disk.add(id(exe))
        return exe

    def _lower(self, args):
        """``(lowered, wall start, perf_counter start)``: the program traced and lowered."""
        import time

        import jax

        started, t = time.time(), time.perf_counter()
        if jax.default_backend() == "cpu":
            # before lowering: JAX's lowering of a LAPACK call initialises LAPACK itself, the
            # plain way, importing the whole of scipy.linalg (0.3 s of a cold granjax fit)
            _initialize_lapack()
        with _without_locations():
            return jax.jit(self.fn).lower(*args), started, t

    def _compile(self, args, path, lowered=None):
        """The executable for ``args`` (from ``lowered``, :meth:`_lower`, where given), written to
        ``path`` where that is not None."""
        import time

        lowered, started, t = lowered or self._lower(args)
        exe = _compile_fresh(lowered, self._options)
        dt = time.perf_counter() - t
        size = 0
        if path is not None:
            try:
                from jax.experimental import serialize_executable

                blob, in_tree, out_tree = serialize_executable.serialize(exe)
                # the names of its custom calls are in the serialised HLO (searching the bytes
                # takes a millisecond; rendering the lowered module as text, 60 ms for a solver)
                needs_lapack = b"lapack_" in blob
                payload = pickle.dumps((blob, in_tree, out_tree, needs_lapack))
                size = len(payload)
                path.parent.mkdir(parents=True, exist_ok=True)
                fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=path.parent)
                with os.fdopen(fd, "wb") as f:
                    f.write(payload)
                os.replace(tmp, path)
            except Exception:  # noqa: BLE001 - caching is an optimisation, never an error
                pass
        report = os.environ.get("GRANJAX_COMPILE_STATS")
        with _stats_lock:  # two compiles may end at once (see prefetch)
            compile_stats["compiled"] += 1
            compile_stats["compile_s"] += dt
            compile_stats["programs"].append({"name": self.name, "compile_s": dt, "bytes": size,
                                              "start": started, "end": started + dt})
            if report:  # a diagnostic: never an error, and written whole (write, then rename)
                import json

                tmp = Path(f"{report}.tmp-{os.getpid()}")
                try:
                    tmp.write_text(json.dumps(compile_stats, indent=1))
                    os.replace(tmp, report)
                except Exception:  # noqa: BLE001 - e.g. a key added by another thread meanwhile
                    pass
        return exe
