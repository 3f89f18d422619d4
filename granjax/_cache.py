"""Compiled programs kept on disk, so that a later process starts warm; public JAX only.

JAX compiles every fit the first time a process meets it; for the Levenberg-Marquardt core with
a scene's model that is seconds of tracing, lowering and XLA compilation. granjax's **program
cache** (:class:`Program`) compiles the scene layer's few jitted programs ahead of time
(``jax.jit(fn).lower(*args).compile()``) and serialises the executables
(``jax.experimental.serialize_executable``) under ``<cache dir>/programs``. A later process loads
the executable directly: no tracing, no lowering, no compilation. It changes no JAX setting.

An entry is keyed by the program, its static configuration, the argument shapes and dtypes, the
versions of granjax, JAX and jaxlib, the processor, XLA's flags and a fingerprint of every source
file of the installed granjax package (computed, so that no module can be forgotten).

**Safety.** An entry is a header, an HMAC-SHA256 of its name and contents under a per-user
secret key, and the payload. The key lives outside the cache, in
``$XDG_CONFIG_HOME/granjax/cache.key`` (default ``~/.config/granjax/cache.key``), created with
mode 0600 in a folder of mode 0700. Nothing is unpickled or executed before its HMAC checks out:
a damaged, truncated, foreign or hand-made entry is never run; it is compiled again (and counted
as ``rejected`` in :data:`compile_stats`). The cache folder must belong to the user and not be
writable by others, and the key file must belong to the user and be readable by nobody else;
otherwise the cache is not used and :data:`compile_stats` ``note`` says why. A read-only cache is
used for loading. Entries are written to a temporary file and renamed, so an interrupted write
never leaves a partial entry; temporary files of processes that died are removed at the next
write. Processes that need the same program at once compile it once: each compile holds
the entry's lock (``<cache dir>/locks``, one empty file per program, ``fcntl.flock``), and a
process that waited for it loads the other one's entry (:func:`_compiling`). With the cache off
(``GRANJAX_CACHE_DIR=off``) every number is the same.

Where: ``$GRANJAX_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/granjax`` (default
``~/.cache/granjax``). ``GRANJAX_CACHE_DIR=off`` (or ``0``/``none``/empty) disables it. The cache
is safe to delete at any time. Which JAX versions it applies to, and its one workaround, are in
:mod:`granjax._jax_compat`.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import hmac
import os
import pickle
import platform
import secrets
import stat
import tempfile
import threading
from pathlib import Path

from . import _jax_compat

__all__ = ["Program", "cache_dir", "enable_compilation_cache", "compile_stats", "trim_compiled"]

_OFF = {"", "0", "off", "none", "false", "no"}
_MAGIC = b"granjax-program/2\n"
#: largest entry read (a solver's is a few MB): a larger file is rejected from its size, unread
MAX_ENTRY_BYTES = 1 << 28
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


#: counts of program loads: ``compiled`` in this process, ``loaded`` from disk, ``reused`` in
#: memory, ``rejected`` (entries whose checksum did not match: compiled again); ``programs``:
#: name, compile seconds (trace, lowering, XLA), executable bytes and the start and end
#: (``time.time()``) of each compiled one; ``note``: why the disk cache is not used, if it is not.
#: With ``GRANJAX_COMPILE_STATS=FILE`` they are written to FILE as JSON after each compile.
compile_stats = {"compiled": 0, "loaded": 0, "reused": 0, "rejected": 0, "compile_s": 0.0, "programs": []}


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
    """Drop granjax's compiled programs held in memory when the process has used ``fraction`` of
    its memory-map budget; return whether it did.

    Why: every XLA CPU executable keeps its machine code in many separate memory mappings, and a
    long-lived process that compiles a few thousand programs (a notebook fitting scenes of many
    shapes) reaches Linux's ``vm.max_map_count`` (65,530 by default); the next ``mmap`` inside
    XLA then fails. Dropping granjax's own executables unmaps them; a later call loads (or
    compiles) them again. JAX's own caches, which hold the user's programs too, are left alone.
    Called before every compile or load; a no-op where the limit is unknown."""
    global _after_trim
    if not _MAP_LIMIT:
        return False
    # after a trim that left many maps (held by objects outside this cache), the next one waits
    # until a tenth of the budget more is used: no recompiling everything at every call
    if _map_count() < max(fraction * _MAP_LIMIT, _after_trim + 0.1 * _MAP_LIMIT):
        return False
    import gc

    with _lock:
        _memory.clear()
    gc.collect()
    compile_stats["trimmed"] = compile_stats.get("trimmed", 0) + 1
    _after_trim = _map_count()
    return True


def cache_dir() -> Path | None:
    """The cache folder (None: disabled)."""
    env = os.environ.get("GRANJAX_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "granjax"


def enable_compilation_cache() -> Path | None:
    """Turn on JAX's persistent compilation cache in ``cache_dir()/jax``; return it (or None).

    For your own code (``granjax.fit.least_squares`` of your models, in a notebook): this sets
    JAX's global ``jax_compilation_cache_dir``, so granjax never calls it itself. While it is on,
    granjax's program cache keeps every program it compiles, except one that JAX's cache served
    (see :mod:`granjax._jax_compat`). Failures to create the folder leave the cache off:
    caching is an optimisation, never an error."""
    base = cache_dir()
    if base is None:
        return None
    path = base / "jax"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    # every program, however quick to compile (JAX's defaults keep only those over 1 s)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def _key_file() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "granjax" / "cache.key"


def _private(path: Path, *, secret: bool) -> str | None:
    """Why ``path`` may not be trusted (None: it may): it must belong to this user and not be
    writable (``secret``: not readable either) by anyone else."""
    try:
        st = os.lstat(path)
    except OSError as exc:
        return f"{path}: {exc.strerror}"
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        return f"{path} belongs to another user"
    if st.st_mode & (0o077 if secret else 0o022):
        return f"{path} is {'readable' if secret else 'writable'} by other users (mode {st.st_mode & 0o777:o})"
    return None


@functools.lru_cache(maxsize=None)
def _secret(path: Path) -> bytes | str:
    """The per-user key (32 random bytes) in ``path``, created on first use; a str says why
    there is none."""
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        if not path.exists():
            fd, tmp = tempfile.mkstemp(prefix=".cache.key.", dir=path.parent)  # mode 0600
            try:
                os.write(fd, secrets.token_bytes(32))
                os.close(fd)
                try:
                    os.link(tmp, path)  # never replaces a key another process made meanwhile
                except FileExistsError:
                    pass
            finally:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass
        why = _private(path, secret=True) or _private(path.parent, secret=False)
        if why:
            return why
        key = path.read_bytes()
    except OSError as exc:
        return f"the cache key {path} cannot be made or read: {exc.strerror or exc}"
    return key if len(key) == 32 else f"the cache key {path} is not 32 bytes"


def _store() -> tuple[Path, bytes] | None:
    """``(programs folder, key)`` where the disk cache may be used, else None (``note`` says
    why)."""
    base = cache_dir()
    if base is None or not _jax_compat.cache_applies():
        return None
    programs = base / "programs"
    try:
        programs.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError:
        pass  # a read-only place: loading may still work
    why = _private(base, secret=False) or _private(programs, secret=False)
    key = _secret(_key_file())
    if isinstance(key, str):
        why = why or key
    if why:
        compile_stats["note"] = f"program cache not used: {why}"
        return None
    return programs, key


def _source_fingerprint() -> str:
    """A hash of every Python source file of the installed granjax package."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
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


@functools.lru_cache(maxsize=None)
def _environment() -> str:
    import jax
    import jaxlib

    from . import __version__

    # the device count and XLA's flags too: an executable is compiled for its process's devices
    # and flags
    return "|".join([__version__, jax.__version__, jaxlib.__version__, platform.machine(), _cpu(),
                     jax.default_backend(), str(jax.devices()[0].device_kind), str(len(jax.devices())),
                     os.environ.get("XLA_FLAGS", ""), str(jax.config.jax_enable_x64), _source_fingerprint()])


def _signature(args) -> str:
    import jax

    leaves, treedef = jax.tree.flatten(args)
    return str(treedef) + ";" + ",".join(f"{getattr(x, 'dtype', type(x).__name__)}{getattr(x, 'shape', ())}"
                                        for x in leaves)


def _seal(key: bytes, name: str, payload) -> bytes:
    mac = hmac.new(key, name.encode() + b"\0", hashlib.sha256)
    mac.update(payload)
    return mac.digest()


#: longest wait for another process's compile of the same program before compiling it here too
LOCK_WAIT_S = 120.0


_held: set = set()  # the compile locks' file descriptors this process holds open now


def _release_in_child() -> None:
    """A forked child shares its parent's open lock files: close its copies, so that a lock is
    never held for the child's whole life (``os.register_at_fork``)."""
    for fd in list(_held):
        try:
            os.close(fd)
        except OSError:
            pass
    _held.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_release_in_child)


def _lock_path(entry: Path) -> Path:
    """The compile lock of the entry ``entry``: ``<cache dir>/locks/<entry name>.lock``."""
    return entry.parent.parent / "locks" / f"{entry.name}.lock"


@contextlib.contextmanager
def _compiling(path: Path | None):
    """Hold the entry's compile lock (``<cache dir>/locks/<entry>.lock``, ``fcntl.flock``) while
    this process compiles it: a second process that needs the same program at the same moment
    (fit-many's workers, a notebook beside a CLI run, two test workers) waits for the first one's
    entry and loads it, instead of compiling it too. Never an error, never a hang: without
    ``fcntl``, or where the lock cannot be made, nothing is locked; a process that dies releases
    its lock (a forked child closes its copy); after :data:`LOCK_WAIT_S` the waiter compiles
    anyway. Yields whether a lock file was opened (then an entry found on disk now was written by
    another process meanwhile)."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        fcntl = None
    fd = None
    if path is not None and fcntl is not None:
        try:
            lock = _lock_path(path)
            lock.parent.mkdir(mode=0o700, exist_ok=True)
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o600)
            _held.add(fd)
        except OSError:
            fd = None
    try:
        if fd is not None:
            import time

            deadline = time.monotonic() + LOCK_WAIT_S
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        break
                    time.sleep(0.05)
                except OSError:
                    break
        yield fd is not None
    finally:
        if fd is not None and fd in _held:
            _held.discard(fd)
            os.close(fd)  # releases the lock


def _remove_stale_temporaries(folder: Path) -> None:
    """Remove ``.tmp-<pid>-*`` files of processes that no longer run (a SIGKILL mid-write)."""
    try:
        names = os.listdir(folder)
    except OSError:
        return
    for name in names:
        if not name.startswith(".tmp-"):
            continue
        try:
            pid = int(name.split("-")[1])
            os.kill(pid, 0)
        except ProcessLookupError:
            try:
                os.unlink(folder / name)
            except OSError:
                pass
        except (ValueError, IndexError, OSError):
            continue


_stats_lock = threading.Lock()  # compile_stats' entries of a compile, and its report file


#: XLA options of a program compiled with ``quick_compile`` on a CPU: XLA:CPU's elemental kernel
#: emitters instead of its newer MLIR fusion emitters, which build an MLIR pipeline per kernel:
#: single programs (one fit, its post quantities) compile in about two thirds of the time and
#: run as fast; batched programs keep XLA's defaults (their vmapped loops run slower this way).
#: Measurements: benchmarks/RESULTS.md. The executables serialise whole (tests/test_cache.py).
QUICK_COMPILE_CPU = {"xla_cpu_use_fusion_emitters": False}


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
        """XLA's compile options for this program (None: XLA's defaults); part of its id."""
        if not self.quick_compile:
            return None
        import jax

        return QUICK_COMPILE_CPU if jax.default_backend() == "cpu" else None

    def _id(self, args) -> str:
        text = f"{self.name}|{self.key!r}|{_signature(args)}|{_environment()}|{self._options}"
        return hashlib.sha256(text.encode()).hexdigest()[:40]

    def _path(self, ident) -> Path | None:
        store = _store()
        return None if store is None else store[0] / f"{self.name}-{ident}.bin"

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

        Why: the scene layer knows which programs it will call before it calls them; loaded (or
        compiled: XLA releases the GIL) on the other core while the fits run, the time is
        hidden."""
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
        # traced and lowered here, so that programs prefetched in turn reach XLA in that order;
        # only XLA's compile, which releases the GIL, runs in the background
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
        return self.executable(*args)(*args)

    @staticmethod
    def _load(path):
        """The executable in the entry ``path``, or None (no entry, or one whose checksum does
        not match: it is removed where the folder allows and counted as ``rejected``)."""
        store = _store()
        if path is None or store is None:
            return None
        try:  # never blocks (a FIFO put there) and reads no more than MAX_ENTRY_BYTES
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
            with os.fdopen(fd, "rb") as f:
                st = os.fstat(f.fileno())
                data = f.read() if stat.S_ISREG(st.st_mode) and st.st_size <= MAX_ENTRY_BYTES else b""
        except OSError:
            return None
        head = len(_MAGIC) + 32
        view = memoryview(data)
        sealed = data[:len(_MAGIC)] == _MAGIC and len(data) > head
        if not (sealed and hmac.compare_digest(view[len(_MAGIC):head], _seal(store[1], path.name, view[head:]))):
            compile_stats["rejected"] += 1
            try:
                path.unlink()
            except OSError:
                pass
            return None
        try:
            from jax.experimental import serialize_executable

            needs_lapack, blob, in_tree, out_tree = pickle.loads(view[head:])  # sealed by us
            if needs_lapack:
                _jax_compat.prepare_lapack()
            exe = serialize_executable.deserialize_and_load(blob, in_tree, out_tree)
        except Exception:  # noqa: BLE001 - an entry of another jaxlib build is compiled again
            return None
        compile_stats["loaded"] += 1
        return exe

    def _lower(self, args):
        """``(lowered, wall start, perf_counter start)``: the program traced and lowered."""
        import time

        import jax

        started, t = time.time(), time.perf_counter()
        return jax.jit(self.fn).lower(*args), started, t

    def _compile(self, args, path, lowered=None):
        """The executable for ``args`` (from ``lowered``, :meth:`_lower`, where given), written to
        ``path`` where that is not None."""
        with _compiling(path) as locked:
            exe = self._load(path) if locked and path.is_file() else None  # another process's entry
            if exe is None:
                exe = self._compile_unlocked(args, path, lowered)
        return exe

    def _compile_unlocked(self, args, path, lowered):
        import time

        lowered, started, t = lowered or self._lower(args)
        with _jax_compat.served() as hit:
            exe = lowered.compile(compiler_options=self._options)
        dt = time.perf_counter() - t
        size = 0
        store = _store()
        if path is not None and store is not None:
            if hit():  # JAX's persistent cache served it: it would serialise without kernels
                compile_stats["note"] = (f"program {self.name} came from JAX's persistent compilation "
                                         "cache and is not kept in granjax's (jaxlib 0.10 serialises "
                                         "such an executable incompletely)")
            else:
                size = self._write(path, store[1], lowered, exe)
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
                    try:
                        tmp.unlink()
                    except OSError:
                        pass
        return exe

    @staticmethod
    def _write(path: Path, key: bytes, lowered, exe) -> int:
        """Write the sealed entry (temporary file, then rename); its size, 0 where it could not
        be written (caching is an optimisation, never an error)."""
        tmp = None
        try:
            from jax.experimental import serialize_executable

            blob, in_tree, out_tree = serialize_executable.serialize(exe)
            needs_lapack = "lapack" in lowered.as_text()
            payload = pickle.dumps((needs_lapack, blob, in_tree, out_tree))
            data = _MAGIC + _seal(key, path.name, payload) + payload
            _remove_stale_temporaries(path.parent)
            fd, tmp = tempfile.mkstemp(prefix=f".tmp-{os.getpid()}-", dir=path.parent)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
            tmp = None
            return len(data)
        except Exception:  # noqa: BLE001 - disk full, read-only folder, an unserialisable program
            return 0
        finally:
            if tmp is not None:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass
