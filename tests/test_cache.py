"""The compiled-program cache (granjax._cache.Program): a later call loads the serialised
executable; a damaged, foreign or hand-made entry is never run; the cache uses public JAX only."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pathlib import Path

from granjax import _cache, _jax_compat


def _program(tag):
    return _cache.Program(f"test-{tag}", lambda x: jnp.cumsum(jnp.sin(x)) * 2.0, ("test", tag))


def test_a_later_process_loads_what_was_compiled(tmp_path, monkeypatch):
    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path))
    x = np.linspace(0.0, 1.0, 7)
    first = np.asarray(_program("load")(x))
    files = list((tmp_path / "programs").glob("test-load-*.bin"))
    assert len(files) == 1
    monkeypatch.setattr(_cache, "_memory", {})  # as in a new process: only the file is left
    loaded = _cache.compile_stats["loaded"]
    again = np.asarray(_program("load")(x))
    assert _cache.compile_stats["loaded"] == loaded + 1
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, np.cumsum(np.sin(x)) * 2.0)


def test_a_prefetched_program_is_loaded_once_for_every_thread_that_needs_it(tmp_path, monkeypatch):
    """``Program.prefetch`` loads an executable in the background; every caller that comes while
    the load is under way waits for it (one load, no compile); a program not on disk is not
    prefetched."""
    import time
    from concurrent.futures import ThreadPoolExecutor

    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path))
    x = np.linspace(0.0, 1.0, 9)
    first = np.asarray(_program("prefetch")(x))
    monkeypatch.setattr(_cache, "_memory", {})  # as in a new process: only the file is left
    slow_load = _cache.Program._load

    def load(path):
        time.sleep(0.5)  # every caller below arrives while this load is under way
        return slow_load(path)

    monkeypatch.setattr(_cache.Program, "_load", staticmethod(load))
    loaded, compiled = _cache.compile_stats["loaded"], _cache.compile_stats["compiled"]
    _program("prefetch").prefetch(x)
    _program("prefetch").prefetch(x)  # already on its way: nothing more
    with ThreadPoolExecutor(4) as pool:
        outs = list(pool.map(lambda _: np.asarray(_program("prefetch")(x)), range(4)))
    assert _cache.compile_stats["loaded"] == loaded + 1
    assert _cache.compile_stats["compiled"] == compiled
    assert not _cache._pending
    for out in outs:
        np.testing.assert_array_equal(out, first)
    _program("never-compiled").prefetch(x)
    assert not _cache._pending




def _hold_compile_lock(prog, x):
    """Take ``prog``'s compile lock for ``x`` as another process would (its own open file)."""
    import fcntl

    path = prog._path(prog._id((x,)))
    lock = _cache._lock_path(path)
    lock.parent.mkdir(mode=0o700, exist_ok=True)
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o600)
    fcntl.flock(fd, fcntl.LOCK_EX)
    return fd, path


def test_a_program_another_process_is_compiling_is_waited_for_and_loaded(tmp_path, monkeypatch):
    """While another process holds a program's compile lock, a call that needs the program waits
    and then loads that process's entry: one compile between them, not two."""
    import threading
    import time

    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(_cache, "LOCK_WAIT_S", 30.0)  # a failure below never stalls the session
    x = np.linspace(0.0, 1.0, 11)
    prog = _program("locked")
    fd, path = _hold_compile_lock(prog, x)
    loaded, compiled = _cache.compile_stats["loaded"], _cache.compile_stats["compiled"]
    out = {}
    waiter = threading.Thread(target=lambda: out.setdefault("y", np.asarray(_program("locked")(x))),
                              daemon=True)
    try:
        waiter.start()
        time.sleep(1.0)  # the waiter has found no entry and waits for the lock
        assert waiter.is_alive() and not path.exists()
        prog._compile_unlocked((x,), path, None)  # "the other process": compiles, writes the entry
        assert _cache.compile_stats["compiled"] == compiled + 1
    finally:
        os.close(fd)  # its compile is done: the lock is released
    waiter.join(60)
    assert not waiter.is_alive()
    assert _cache.compile_stats["compiled"] == compiled + 1  # the waiter compiled nothing
    assert _cache.compile_stats["loaded"] == loaded + 1
    np.testing.assert_array_equal(out["y"], np.cumsum(np.sin(x)) * 2.0)


def test_a_compile_lock_never_held_forever_blocks_a_fit(tmp_path, monkeypatch):
    """A lock that is not released (a process stopped with SIGSTOP) delays a compile by at most
    LOCK_WAIT_S; then the program is compiled here and runs."""
    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(_cache, "LOCK_WAIT_S", 0.3)
    x = np.linspace(0.0, 1.0, 12)
    import time

    polls = []
    real_sleep = time.sleep
    monkeypatch.setattr(time, "sleep", lambda s: polls.append(s) or real_sleep(s))
    fd, _ = _hold_compile_lock(_program("stuck"), x)
    try:
        compiled = _cache.compile_stats["compiled"]
        np.testing.assert_array_equal(np.asarray(_program("stuck")(x)), np.cumsum(np.sin(x)) * 2.0)
        assert _cache.compile_stats["compiled"] == compiled + 1
        assert sum(polls) >= 0.3  # it waited for the lock, LOCK_WAIT_S, before compiling
    finally:
        os.close(fd)


def _entry(tmp_path, tag):
    (path,) = (tmp_path / "programs").glob(f"test-{tag}-*.bin")
    return path


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A program cache of this test's own, and its key outside it."""
    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    monkeypatch.setattr(_cache, "_memory", {})
    _cache._secret.cache_clear()
    yield tmp_path / "cache"
    _cache._secret.cache_clear()


@pytest.mark.parametrize("damage", ["flip", "truncate", "empty", "other_name"])
def test_a_damaged_entry_is_compiled_again_never_run(cache, damage):
    """An entry changed on disk (one bit, cut short, emptied, or a valid entry of another
    program under this one's name) fails its checksum: compiled again, counted as rejected,
    the same numbers."""
    x = np.linspace(0.0, 1.0, 11)
    expected = np.asarray(_program("damaged")(x))
    path = _entry(cache, "damaged")
    data = bytearray(path.read_bytes())
    if damage == "flip":
        data[len(data) // 2] ^= 0x10
    elif damage == "truncate":
        data = data[: len(data) // 3]
    elif damage == "empty":
        data = bytearray()
    else:
        _cache.Program("test-other", lambda x: jnp.cos(x), ("test", "other"))(x)
        data = bytearray(_entry(cache, "other").read_bytes())
    path.write_bytes(bytes(data))
    _cache._memory.clear()
    stats = dict(_cache.compile_stats)
    got = np.asarray(_program("damaged")(x))
    np.testing.assert_array_equal(got, expected)
    assert _cache.compile_stats["rejected"] == stats["rejected"] + 1
    assert _cache.compile_stats["compiled"] == stats["compiled"] + 1
    assert _cache.compile_stats["loaded"] == stats["loaded"]
    _cache._memory.clear()
    np.asarray(_program("damaged")(x))  # written anew: the next process loads it
    assert _cache.compile_stats["loaded"] == stats["loaded"] + 1


def test_a_hand_made_entry_never_runs_its_code(cache, tmp_path):
    """A pickle put into the cache by someone else (it would create a file when unpickled) is
    rejected by its missing HMAC before anything is unpickled."""
    import pickle

    x = np.linspace(0.0, 1.0, 5)
    _program("evil")(x)
    path = _entry(cache, "evil")
    witness = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(witness), "w"))

    for payload in (pickle.dumps(Evil()), _cache._MAGIC + b"\0" * 32 + pickle.dumps(Evil())):
        path.write_bytes(payload)
        _cache._memory.clear()
        np.testing.assert_array_equal(np.asarray(_program("evil")(x)), np.cumsum(np.sin(x)) * 2.0)
        assert not witness.exists()


def test_an_entry_sealed_with_another_users_key_is_rejected(cache, tmp_path, monkeypatch):
    x = np.linspace(0.0, 1.0, 5)
    _program("keyed")(x)
    _cache._memory.clear()
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "other-user"))
    _cache._secret.cache_clear()
    rejected = _cache.compile_stats["rejected"]
    _program("keyed")(x)
    assert _cache.compile_stats["rejected"] == rejected + 1


def test_the_key_is_private_and_outside_the_cache(cache, tmp_path):
    _program("key")(np.ones(3))
    key = tmp_path / "config" / "granjax" / "cache.key"
    assert key.is_file() and len(key.read_bytes()) == 32
    assert os.stat(key).st_mode & 0o077 == 0 and os.stat(key.parent).st_mode & 0o077 == 0
    assert not any(p.name == "cache.key" for p in cache.rglob("*"))


@pytest.mark.parametrize("what", ["cache", "key"])
def test_a_cache_others_may_write_is_not_used(cache, tmp_path, what):
    """A cache folder writable by other users (or a key readable by them) could hold entries
    someone else made: the cache is then not used at all, and compile_stats says why."""
    x = np.linspace(0.0, 1.0, 4)
    _program("open")(x)
    if what == "cache":
        os.chmod(cache, 0o777)
    else:
        os.chmod(tmp_path / "config" / "granjax" / "cache.key", 0o644)
    _cache._secret.cache_clear()
    _cache._memory.clear()
    stats = dict(_cache.compile_stats)
    np.testing.assert_array_equal(np.asarray(_program("open")(x)), np.cumsum(np.sin(x)) * 2.0)
    assert _cache.compile_stats["loaded"] == stats["loaded"]
    assert _cache.compile_stats["compiled"] == stats["compiled"] + 1
    assert ("writable by other users" if what == "cache" else "readable by other users") in _cache.compile_stats["note"]
    assert not _program("open").is_ready(x) or _cache._memory


def test_loading_writes_nothing_so_a_read_only_cache_serves(cache):
    """A load leaves the cache folder exactly as it was (no marker files: a read-only cache is
    used, and an interrupted load leaves nothing that invalidates a good entry)."""
    x = np.linspace(0.0, 1.0, 6)
    _program("ro")(x)
    before = sorted((p.name, p.stat().st_mtime_ns) for p in (cache / "programs").iterdir())
    _cache._memory.clear()
    loaded = _cache.compile_stats["loaded"]
    _program("ro")(x)
    assert _cache.compile_stats["loaded"] == loaded + 1
    assert sorted((p.name, p.stat().st_mtime_ns) for p in (cache / "programs").iterdir()) == before


def test_failed_and_interrupted_writes_leave_no_temporary_files(cache, monkeypatch):
    """A write that fails (a full disk) removes its temporary file; the temporary file of a
    process that died mid-write (SIGKILL) is removed by the next write."""
    import subprocess
    import sys

    x = np.linspace(0.0, 1.0, 7)
    _program("tmp-a")(x)
    programs = cache / "programs"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    (programs / f".tmp-{dead}-abc").write_bytes(b"partial")
    (programs / f".tmp-{os.getpid()}-mine").write_bytes(b"being written")  # alive: left alone

    real_fdopen = os.fdopen

    def full_disk(fd, *args, **kwargs):
        f = real_fdopen(fd, *args, **kwargs)

        class Full:
            def __enter__(self):
                return self

            def __exit__(self, *exc):
                f.close()

            def write(self, data):
                raise OSError(28, "No space left on device")

        return Full()

    monkeypatch.setattr(_cache.os, "fdopen", full_disk)
    np.asarray(_program("tmp-b")(x))  # runs although its entry could not be written
    monkeypatch.setattr(_cache.os, "fdopen", real_fdopen)
    names = sorted(p.name for p in programs.iterdir())
    assert names == sorted([_entry(cache, "tmp-a").name, f".tmp-{os.getpid()}-mine"])


def test_the_key_of_an_entry_covers_every_source_file_of_the_package(tmp_path, monkeypatch):
    """The fingerprint is computed over every .py file of the package (no hand-kept list): a
    change in any module, a plotting one too, gives other entries."""
    import shutil

    import granjax

    copy = tmp_path / "granjax"
    shutil.copytree(Path(granjax.__file__).parent, copy, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(_cache, "__file__", str(copy / "_cache.py"))
    first = _cache._source_fingerprint()
    assert first == _cache._source_fingerprint()
    for name in ("plot/_common.py", "scene/_load.py", "_text.py"):
        with open(copy / name, "a") as f:
            f.write("\n# changed\n")
        assert _cache._source_fingerprint() != first
        first = _cache._source_fingerprint()


def test_with_the_cache_off_the_numbers_are_the_same(cache, monkeypatch):
    x = np.linspace(0.0, 2.0, 13)
    on = np.asarray(_program("onoff")(x))
    monkeypatch.setenv("GRANJAX_CACHE_DIR", "off")
    _cache._memory.clear()
    off = np.asarray(_program("onoff")(x))
    np.testing.assert_array_equal(on, off)


_JAX_CACHE_PROBE = '''
import json, sys
import jax, jax.numpy as jnp, numpy as np
import granjax
from granjax import _cache
x = np.linspace(0.0, 1.0, 8)
if sys.argv[1] == "on":
    granjax.enable_compilation_cache()  # the user's choice: JAX's persistent cache on
progs = [_cache.Program(f"test-jaxcache-{t}", lambda x, t=t: jnp.cumsum(jnp.sin(x)) + len(t), ("jc", t))
         for t in sys.argv[2:]]
outs = [np.asarray(p(x)).tolist() for p in progs]
print(json.dumps({"outs": outs, **{k: v for k, v in _cache.compile_stats.items() if k != "programs"}}))
'''


def test_with_jax_s_persistent_cache_on_only_a_served_executable_is_not_kept(cache, tmp_path):
    """An executable JAX's persistent cache served serialises without its kernels (jaxlib 0.10).
    With that cache on (the user's choice), a fresh compile is kept and loads whole in a later
    process; a compile the cache served (recognised by JAX's public monitoring event) is not
    written, and compile_stats says why."""
    import json
    import subprocess
    import sys

    probe = tmp_path / "probe.py"
    probe.write_text(_JAX_CACHE_PROBE)

    def run(*argv):
        out = subprocess.run([sys.executable, str(probe), *argv], env=dict(os.environ), capture_output=True,
                             text=True, check=True).stdout
        return json.loads(out.strip().splitlines()[-1])

    first = run("on", "a")  # fresh: written to both caches
    assert first["compiled"] == 1 and len(list((cache / "programs").glob("test-jaxcache-a-*"))) == 1
    second = run("on", "a")  # loaded from granjax's entry, kernels and all
    assert second["loaded"] == 1 and second["compiled"] == 0 and second["outs"] == first["outs"]
    for p in (cache / "programs").glob("test-jaxcache-a-*"):
        p.unlink()
    third = run("on", "a")  # JAX's cache serves the compile: not written
    assert third["compiled"] == 1 and "JAX's persistent compilation cache" in third["note"]
    assert not list((cache / "programs").glob("test-jaxcache-a-*"))
    assert third["outs"] == first["outs"]


def test_where_the_cache_does_not_apply_programs_are_plain_jit(cache, monkeypatch):
    monkeypatch.setattr(_jax_compat, "TESTED", ())
    x = np.linspace(0.0, 1.0, 5)
    np.testing.assert_array_equal(np.asarray(_program("untested")(x)), np.cumsum(np.sin(x)) * 2.0)
    assert not (cache / "programs").exists() or not list((cache / "programs").iterdir())


def test_the_package_uses_no_private_jax_and_replaces_no_jax_or_scipy_function():
    """No ``jax._src`` import, and no assignment to an attribute of a JAX or SciPy module, in any
    source file of the package (the program cache once patched JAX's lowering)."""
    import ast
    import re

    import granjax

    root = Path(granjax.__file__).parent
    offenders = []
    for path in sorted(root.rglob("*.py")):
        text = path.read_text()
        if re.search(r"jax\._src|jax\.interpreters|jaxlib\.(?!__version__)", text):
            offenders.append(f"{path.name}: private JAX")
        for node in ast.walk(ast.parse(text)):
            targets = node.targets if isinstance(node, ast.Assign) else (
                [node.target] if isinstance(node, (ast.AugAssign, ast.AnnAssign)) else [])
            for t in targets:
                base = t
                while isinstance(base, ast.Attribute):
                    base = base.value
                if isinstance(t, ast.Attribute) and isinstance(base, ast.Name) and base.id in (
                        "jax", "jnp", "lax", "jaxlib", "scipy", "mlir", "xla_client"):
                    offenders.append(f"{path.name}:{node.lineno}")
        if "clear_caches" in text or "gc.freeze" in text:
            offenders.append(f"{path.name}: clears or freezes caches")
    assert offenders == []


# Skipped off Linux only: there is no vm.max_map_count (nor /proc/self/maps) to measure, and
# trim_compiled is then a no-op, which test_no_trim_where_the_map_limit_is_unknown asserts. CI
# and the project's machines are Linux, where this test always runs.
@pytest.mark.skipif(not _cache._MAP_LIMIT, reason="no vm.max_map_count on this system (not Linux): "
                    "trim_compiled is a no-op there, tested by test_no_trim_where_the_map_limit_is_unknown")
@pytest.mark.slow
def test_compiled_programs_are_dropped_before_the_map_budget_runs_out(monkeypatch, no_program_cache):
    # Each XLA CPU executable holds ~18 memory maps; a worker that kept thousands reached
    # vm.max_map_count and died with SIGSEGV inside XLA. Here the budget is set just above the
    # current use, 40 programs are compiled, and trimming must give the maps back.
    monkeypatch.setattr(_cache, "_memory", {})
    monkeypatch.setattr(_cache, "_after_trim", 0)
    progs = [_cache.Program(f"test-maps-{i}", lambda x, i=i: jnp.cumsum(jnp.sin(x)) * i, ("maps", i))
             for i in range(40)]
    x = np.linspace(0.0, 1.0, 9)
    before = _cache._map_count()
    for p in progs:
        p(x)
    grown = _cache._map_count()
    assert len(_cache._memory) == 40
    assert grown - before > 40  # several maps per executable: the reason for trimming
    monkeypatch.setattr(_cache, "_MAP_LIMIT", grown + 1)
    trimmed = _cache.compile_stats.get("trimmed", 0)
    assert not _cache.trim_compiled(1.0)  # under the budget: nothing dropped
    assert len(_cache._memory) == 40
    assert _cache.trim_compiled(0.9)
    assert _cache.compile_stats["trimmed"] == trimmed + 1
    assert _cache._memory == {}
    # granjax gives its executables back; JAX's own lowering caches, which also hold the user's
    # programs, are the caller's to empty (the test session does, as here: tests/conftest.py)
    jax.clear_caches()
    assert _cache._map_count() < before + (grown - before) / 2
    # a program called after the trim compiles again and gives the same numbers
    np.testing.assert_array_equal(np.asarray(progs[3](x)), np.cumsum(np.sin(x)) * 3)


def test_maps_held_elsewhere_do_not_make_every_call_trim(monkeypatch):
    # where the maps a trim leaves are still above the threshold (held by objects outside the
    # caches), the next trim waits for a tenth of the budget more: no recompiling at every call
    monkeypatch.setattr(_cache, "_MAP_LIMIT", 1)
    monkeypatch.setattr(_cache, "_after_trim", 0)
    assert _cache.trim_compiled(0.5)  # first everything this process can give back
    now = _cache._map_count()
    monkeypatch.setattr(_cache, "_MAP_LIMIT", now + 10)
    monkeypatch.setattr(_cache, "_after_trim", 0)
    assert _cache.trim_compiled(0.5)
    left = _cache._after_trim
    assert left > 0.5 * _cache._MAP_LIMIT
    assert not _cache.trim_compiled(0.5)  # still above the threshold, but nothing grew
    monkeypatch.setattr(_cache, "_after_trim", left - 0.1 * _cache._MAP_LIMIT - 1)
    assert _cache.trim_compiled(0.5)  # a tenth of the budget more in use: trims again


def test_no_trim_where_the_map_limit_is_unknown(monkeypatch):
    monkeypatch.setattr(_cache, "_MAP_LIMIT", 0)
    assert not _cache.trim_compiled(0.0)


_QUICK_PROBE = '''
import json, sys
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from granjax import _cache

def fn(x, flag):  # the branch not taken in the first process holds an iota and a gather
    return jax.lax.cond(flag, lambda: jnp.arange(x.shape[0]) * jnp.sum(x) + x[::-1],
                        lambda: jnp.cumsum(jnp.exp(x)) / 3.0)

prog = _cache.Program("quick-probe", fn, "quick-probe-v1", quick_compile=True)
x = np.linspace(0.0, 1.0, 9)
outs = [np.asarray(prog(x, flag)).tolist() for flag in map(bool, sys.argv[1:])]
stats = {k: v for k, v in _cache.compile_stats.items() if k != "programs"}
print(json.dumps({"outs": outs, **stats}))
'''


def test_a_quick_compiled_program_is_written_whole_and_runs_in_a_later_process(tmp_path):
    """A program compiled with ``quick_compile`` (XLA:CPU's elemental emitters) is serialised
    with every kernel: a later process loads it and runs both branches, the one never run where
    it was compiled included, with the values NumPy gives."""
    import json
    import subprocess
    import sys

    env = dict(os.environ, GRANJAX_CACHE_DIR=str(tmp_path))
    probe = tmp_path / "probe.py"
    probe.write_text(_QUICK_PROBE)

    def run(*flags):
        out = subprocess.run([sys.executable, str(probe), *flags], env=env, capture_output=True,
                             text=True, check=True).stdout
        return json.loads(out.strip().splitlines()[-1])

    first = run("")  # the cumsum branch only
    assert first["compiled"] == 1 and first["loaded"] == 0
    second = run("1", "")
    assert second["loaded"] == 1 and second["compiled"] == 0 and second.get("broken", 0) == 0, second
    x = np.linspace(0.0, 1.0, 9)
    np.testing.assert_allclose(second["outs"][0], np.arange(9) * x.sum() + x[::-1], rtol=1e-15)
    np.testing.assert_allclose(second["outs"][1], np.cumsum(np.exp(x)) / 3.0, rtol=1e-14)
    assert second["outs"][1] == first["outs"][0]


_LAPACK_PROBE = '''
import json, sys
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from granjax import _cache

def fn(a):  # one LAPACK call each (geqrf, gesdd) on a CPU
    return jnp.linalg.qr(a, mode="r"), jnp.linalg.svd(a, compute_uv=False)

a = np.vander(np.linspace(0.5, 2.0, 7), 4)
r, s = _cache.Program("lapack-probe", fn, "lapack-probe-v1")(a)
print(json.dumps({"r": np.asarray(r).tolist(), "s": np.asarray(s).tolist(),
                  "loaded": _cache.compile_stats["loaded"]}))
'''


def test_a_lapack_program_loaded_by_a_later_process_runs(tmp_path):
    """A later process that loads a program with LAPACK calls initialises jaxlib's LAPACK
    kernels first (``_jax_compat.prepare_lapack``, by lowering one LAPACK operation): the
    program runs with NumPy's factors."""
    import json
    import subprocess
    import sys

    env = dict(os.environ, GRANJAX_CACHE_DIR=str(tmp_path))
    probe = tmp_path / "probe.py"
    probe.write_text(_LAPACK_PROBE)

    def run():
        out = subprocess.run([sys.executable, str(probe)], env=env, capture_output=True, text=True,
                             check=True).stdout
        return json.loads(out.strip().splitlines()[-1])

    first, second = run(), run()
    assert first["loaded"] == 0 and second["loaded"] == 1
    a = np.vander(np.linspace(0.5, 2.0, 7), 4)
    np.testing.assert_allclose(np.abs(second["r"]), np.abs(np.linalg.qr(a, mode="r")), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(second["s"], np.linalg.svd(a, compute_uv=False), rtol=1e-13)
    assert second["r"] == first["r"] and second["s"] == first["s"]




def test_an_oversized_or_special_entry_is_rejected_unread(cache, monkeypatch):
    """An entry larger than MAX_ENTRY_BYTES (a sparse 8 GB file once took 23 GB) or one that is
    not a regular file (a FIFO would block the read) is rejected from its metadata."""
    x = np.linspace(0.0, 1.0, 6)
    _program("big")(x)
    path = _entry(cache, "big")
    monkeypatch.setattr(_cache, "MAX_ENTRY_BYTES", 1000)
    _cache._memory.clear()
    rejected = _cache.compile_stats["rejected"]
    real_read = _cache.os.fdopen

    def fdopen(fd, *args, **kwargs):
        f = real_read(fd, *args, **kwargs)
        f.read = lambda *a: (_ for _ in ()).throw(AssertionError("read"))
        return f

    monkeypatch.setattr(_cache.os, "fdopen", fdopen)
    np.testing.assert_array_equal(np.asarray(_program("big")(x)), np.cumsum(np.sin(x)) * 2.0)
    assert _cache.compile_stats["rejected"] == rejected + 1
    monkeypatch.setattr(_cache.os, "fdopen", real_read)
    os.remove(path)
    os.mkfifo(path)
    _cache._memory.clear()
    np.testing.assert_array_equal(np.asarray(_program("big")(x)), np.cumsum(np.sin(x)) * 2.0)
