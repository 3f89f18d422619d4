"""The compiled-program cache (granjax._cache.Program): a later call loads the serialised
executable; an entry that cannot run (a kernel missing from it) is dropped and compiled again."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax import _cache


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


def test_a_program_prefetched_to_compile_is_compiled_once_in_the_background(tmp_path, monkeypatch):
    """``prefetch(..., compile=True)`` of a program that is not on disk compiles it in a thread
    of its own while this thread compiles another; the call that needs it waits for that one
    compile (no second one), and JAX's persistent cache, switched off around every fresh
    compile, is on again once both are done."""
    from jax.experimental.compilation_cache import compilation_cache as cc

    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(_cache, "_memory", {})
    before = jax.config.jax_compilation_cache_dir, jax.config.jax_enable_compilation_cache
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "jax"))
    jax.config.update("jax_enable_compilation_cache", True)
    try:
        _compiled_in_the_background(tmp_path, monkeypatch)
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_enable_compilation_cache", before[1])
        cc.reset_cache()


def _compiled_in_the_background(tmp_path, monkeypatch):
    import threading
    import time

    started, threads = [], set()
    real = _cache._compile_fresh

    def compile_fresh(lowered, options=None):
        started.append(time.perf_counter())
        threads.add(threading.current_thread().name)
        time.sleep(0.3)  # both compiles are under way at once
        return real(lowered, options)

    monkeypatch.setattr(_cache, "_compile_fresh", compile_fresh)
    x = np.linspace(0.0, 1.0, 11)
    compiled = _cache.compile_stats["compiled"]
    background = _program("background-compile")
    background.prefetch(x, compile=True)
    background.prefetch(x, compile=True)  # on its way: nothing more
    here = np.asarray(_cache.Program("test-foreground", lambda x: jnp.cos(x) + 1.0, ("fg",))(x))
    out = np.asarray(background(x))
    assert _cache.compile_stats["compiled"] == compiled + 2
    assert len(threads) == 2 and any(t.startswith("granjax-compile") for t in threads)
    assert abs(started[1] - started[0]) < 0.3  # the two overlapped
    assert not _cache._pending
    assert jax.config.jax_enable_compilation_cache and _cache._fresh[0] == 0
    np.testing.assert_array_equal(out, np.cumsum(np.sin(x)) * 2.0)
    np.testing.assert_array_equal(here, np.cos(x) + 1.0)
    assert len(list((tmp_path / "programs").glob("test-background-compile-*.bin"))) == 1


def test_programs_prefetched_to_compile_in_turn_reach_xla_in_that_order_and_compile_at_once(
        tmp_path, monkeypatch):
    """Two programs prefetched with ``compile=True`` one after the other (a fit's solver, then
    its post-fit quantities) are lowered in the calling thread, in that order, and compiled by
    XLA in two background threads at the same time; each is compiled once, and the calls find
    them compiled."""
    import threading
    import time

    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(_cache, "_memory", {})
    events, real = [], _cache._compile_fresh

    def compile_fresh(lowered, options=None):
        events.append((lowered.as_text().count("cosine"), threading.current_thread().name,
                       time.perf_counter()))
        time.sleep(1.0)  # the second compile starts while the first is under way
        return real(lowered, options)

    monkeypatch.setattr(_cache, "_compile_fresh", compile_fresh)
    x = np.linspace(0.0, 1.0, 11)
    compiled = _cache.compile_stats["compiled"]
    first = _cache.Program("test-first", lambda x: jnp.cos(x) * 3.0, ("first",))
    second = _program("second")
    first.prefetch(x, compile=True)
    second.prefetch(x, compile=True)
    assert np.asarray(second(x)).tolist() == (np.cumsum(np.sin(x)) * 2.0).tolist()
    assert np.asarray(first(x)).tolist() == (np.cos(x) * 3.0).tolist()
    assert _cache.compile_stats["compiled"] == compiled + 2
    assert [e[0] > 0 for e in events] == [True, False]  # the first program reached XLA first
    assert all(e[1].startswith("granjax-compile") for e in events)
    assert len({e[1] for e in events}) == 2 and events[1][2] - events[0][2] < 1.0  # at once
    assert not _cache._pending


class _Pending:
    """An asynchronously dispatched result whose program fails when it is waited for."""

    def block_until_ready(self):
        raise jax.errors.JaxRuntimeError("NOT_FOUND: Function wrapped_broadcast.5 not found (type id: 1)")


@pytest.mark.parametrize("when", ["at the call", "when the result is read"])
def test_an_entry_missing_a_kernel_is_compiled_again(tmp_path, monkeypatch, when):
    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path))
    x = np.linspace(0.0, 1.0, 5)
    monkeypatch.setattr(_cache, "_memory", {})  # compiled here, written to this tmp_path
    prog = _program("broken")
    expected = np.asarray(prog(x))
    monkeypatch.setattr(_cache, "_memory", {})

    def broken(*args):
        if when == "when the result is read":
            return _Pending()
        raise jax.errors.JaxRuntimeError("NOT_FOUND: Function broadcast_copy_fusion not found (type id: 1)")

    real_load = _cache.Program._load

    def load(path):
        exe = real_load(path)
        assert exe is not None
        _cache._from_disk.add(id(broken))
        return broken

    monkeypatch.setattr(_cache.Program, "_load", staticmethod(load))
    before = _cache.compile_stats.get("broken", 0)
    got = np.asarray(_program("broken")(x))
    np.testing.assert_array_equal(got, expected)
    assert _cache.compile_stats["broken"] == before + 1
    assert len(list((tmp_path / "programs").glob("test-broken-*.bin"))) == 1  # written anew


def test_threads_that_meet_one_broken_entry_compile_it_once(tmp_path, monkeypatch):
    """The chunks of a batch call one program from several threads: where its loaded entry is
    missing a kernel, the first thread compiles it again and the others use that."""
    import threading

    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path))
    x = np.linspace(0.0, 1.0, 6)
    monkeypatch.setattr(_cache, "_memory", {})
    expected = np.asarray(_program("broken-threads")(x))
    monkeypatch.setattr(_cache, "_memory", {})
    gate = threading.Barrier(3)

    def broken(*args):
        gate.wait(timeout=30)  # all three threads hold the broken entry before any compiles
        raise jax.errors.JaxRuntimeError("NOT_FOUND: Function broadcast_copy_fusion not found (type id: 1)")

    def load(path):
        _cache._from_disk.add(id(broken))
        return broken

    monkeypatch.setattr(_cache.Program, "_load", staticmethod(load))
    compiled = _cache.compile_stats["compiled"]
    out = [None] * 3

    def call(i):
        out[i] = np.asarray(_program("broken-threads")(x))

    threads = [threading.Thread(target=call, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert _cache.compile_stats["compiled"] == compiled + 1
    for got in out:
        np.testing.assert_array_equal(got, expected)


def test_other_runtime_errors_are_not_swallowed(tmp_path, monkeypatch):
    monkeypatch.setenv("GRANJAX_CACHE_DIR", "off")
    prog = _cache.Program("test-raise", lambda x: x, ("test", "raise"))

    class Boom(RuntimeError):
        pass

    def exe(*args):
        raise Boom("RESOURCE_EXHAUSTED: out of memory")

    monkeypatch.setattr(prog, "executable", lambda *args: exe)
    _cache._from_disk.add(id(exe))
    try:
        prog(np.zeros(2))
    except Boom:
        pass
    else:  # pragma: no cover
        raise AssertionError("the error was swallowed")


def test_an_entry_whose_loader_died_is_compiled_again(tmp_path, monkeypatch):
    """A process that crashed in jaxlib's native deserialisation leaves its ``.loading-<pid>``
    marker: the next process removes that entry and compiles the program again (once)."""
    import subprocess
    import sys

    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(_cache, "_memory", {})
    x = np.linspace(0.0, 1.0, 6)
    expected = np.asarray(_program("died")(x))
    (entry,) = (tmp_path / "programs").glob("test-died-*.bin")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    (entry.parent / f"{entry.name}.loading-{dead}").touch()
    alive = entry.parent / f"{entry.name}.loading-{os.getpid()}-x"  # not a pid: ignored
    alive.touch()
    monkeypatch.setattr(_cache, "_memory", {})
    stats = dict(_cache.compile_stats)
    got = np.asarray(_program("died")(x))
    np.testing.assert_array_equal(got, expected)
    assert _cache.compile_stats["compiled"] == stats["compiled"] + 1
    assert _cache.compile_stats["loaded"] == stats["loaded"]
    assert not list(entry.parent.glob(f"{entry.name}.loading-{dead}"))
    assert entry.is_file()  # written anew
    monkeypatch.setattr(_cache, "_memory", {})
    np.asarray(_program("died")(x))  # a later process loads it again
    assert _cache.compile_stats["loaded"] == stats["loaded"] + 1


# Skipped off Linux only: there is no vm.max_map_count (nor /proc/self/maps) to measure, and
# trim_compiled is then a no-op, which test_no_trim_where_the_map_limit_is_unknown asserts. CI
# and the project's machines are Linux, where this test always runs.
@pytest.mark.skipif(not _cache._MAP_LIMIT, reason="no vm.max_map_count on this system (not Linux): "
                    "trim_compiled is a no-op there, tested by test_no_trim_where_the_map_limit_is_unknown")
def test_compiled_programs_are_dropped_before_the_map_budget_runs_out(monkeypatch, no_program_cache):
    # Each XLA CPU executable holds ~18 memory maps; a worker that kept thousands reached
    # vm.max_map_count and died with SIGSEGV inside XLA. Here the budget is set just above the
    # current use, 40 programs are compiled, and trimming must give the maps back.
    monkeypatch.setattr(_cache, "_memory", {})
    monkeypatch.setattr(_cache, "_from_disk", set())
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


_PROBE = '''
import json, sys
import jax, jax.numpy as jnp, numpy as np
import granjax
from granjax import _cache
granjax.enable_compilation_cache()  # JAX's persistent cache on, as in the CLI and the notebooks

def fn(x, y):
    def body(c, _):
        return jnp.tanh(c @ y) + jnp.sort(c, axis=0) * 0.1, None
    z, _ = jax.lax.scan(body, x, None, length=5)
    return jnp.linalg.solve(y @ y.T + 3 * jnp.eye(y.shape[0]), z).sum() + jnp.cumsum(z).max()

args = (jnp.asarray(np.linspace(0, 1, 64).reshape(8, 8)), jnp.asarray(np.eye(8) + 0.1))
if sys.argv[1] == "jit":  # the same program compiled by plain jax.jit: JAX's cache holds it
    out = jax.jit(fn).lower(*args).compile()(*args)
else:
    out = _cache.Program("probe", fn, "probe-v1")(*args)
stats = {k: v for k, v in _cache.compile_stats.items() if k != "programs"}
print(json.dumps({"out": float(out), **stats}))
'''


def test_a_program_that_jax_s_cache_holds_is_written_whole(tmp_path):
    """A program compiled while JAX's persistent cache already holds it (a granjax upgrade that
    leaves the program unchanged, a deleted programs/ folder) is written so that the next
    process loads and runs it: no NOT_FOUND "Function ... not found", no compiling again.

    Before _compile_fresh, jaxlib 0.10.2 serialised the executable JAX's cache served without
    its kernels; every later process found the entry broken and compiled again (this probe:
    "broken": 1 in the third process)."""
    import json
    import subprocess
    import sys

    env = dict(os.environ, GRANJAX_CACHE_DIR=str(tmp_path))
    probe = tmp_path / "probe.py"
    probe.write_text(_PROBE)

    def run(mode):
        out = subprocess.run([sys.executable, str(probe), mode], env=env, capture_output=True, text=True,
                             check=True).stdout
        return json.loads(out.strip().splitlines()[-1])

    first = run("jit")
    assert list((tmp_path / "jax").iterdir()), "JAX's persistent cache wrote nothing"
    second = run("program")  # JAX's cache could serve it; granjax compiles it afresh
    assert second["compiled"] == 1 and second["loaded"] == 0
    third = run("program")
    assert third["loaded"] == 1 and third["compiled"] == 0 and third.get("broken", 0) == 0, third
    assert first["out"] == second["out"] == third["out"]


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


def test_quick_compile_sets_xla_options_on_a_cpu_only_for_programs_that_ask(tmp_path, monkeypatch):
    """``quick_compile`` programs are compiled with QUICK_COMPILE_CPU (on this CPU backend), the
    others with XLA's defaults; the option is part of the program's cache entry."""
    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(_cache, "_memory", {})
    seen = []
    real = _cache._compile_fresh

    def spy(lowered, options=None):
        seen.append(options)
        return real(lowered, options)

    monkeypatch.setattr(_cache, "_compile_fresh", spy)
    x = np.linspace(0.0, 1.0, 5)
    fn = lambda x: jnp.cumsum(jnp.sin(x)) * 2.0  # noqa: E731
    quick = _cache.Program("test-quick", fn, ("test", "quick"), quick_compile=True)
    plain = _cache.Program("test-quick", fn, ("test", "quick"))
    assert jax.default_backend() == "cpu"
    np.testing.assert_array_equal(np.asarray(quick(x)), np.asarray(plain(x)))
    assert seen == [_cache.QUICK_COMPILE_CPU, None]
    assert quick._id((x,)) != plain._id((x,))


_LAPACK_PROBE = '''
import json, sys
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from granjax import _cache

def fn(a):  # one LAPACK call each (geqrf, gesdd) on a CPU
    return jnp.linalg.qr(a, mode="r"), jnp.linalg.svd(a, compute_uv=False)

a = np.vander(np.linspace(0.5, 2.0, 7), 4)
r, s = _cache.Program("lapack-probe", fn, "lapack-probe-v1")(a)
loaded_without = "scipy.linalg" not in sys.modules
import scipy.linalg, scipy.linalg.cython_lapack  # the real package, whole, as ever
print(json.dumps({"r": np.asarray(r).tolist(), "s": np.asarray(s).tolist(),
                  "loaded": _cache.compile_stats["loaded"],
                  "scipy_linalg_after": [loaded_without, hasattr(scipy.linalg, "cython_lapack"),
                                         scipy.linalg.svdvals(a).tolist()]}))
'''


def test_a_lapack_program_loads_without_importing_scipy_linalg_which_still_imports_whole(tmp_path):
    """A later process that loads a program with LAPACK calls initialises jaxlib's LAPACK
    kernels without importing ``scipy.linalg`` (``_cache._initialize_lapack``): the program runs
    with NumPy's factors, no ``scipy.linalg`` module is left behind, and importing
    ``scipy.linalg`` afterwards gives the whole package."""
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
    loaded_without, whole, svdvals = second["scipy_linalg_after"]
    assert loaded_without and whole
    np.testing.assert_allclose(svdvals, second["s"], rtol=1e-13)


def test_programs_are_lowered_without_source_locations_and_the_lowering_is_restored(tmp_path, monkeypatch):
    """granjax's programs are lowered without source locations (``_cache._without_locations``):
    the serialised executable carries no name stack of this test's function, computes what a
    plain ``jax.jit`` computes, bit for bit, and JAX's own lowering keeps its locations
    afterwards, also after a lowering that raised."""
    from jax._src.interpreters import mlir
    from jax.experimental import serialize_executable

    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path))
    original = mlir.source_info_to_location

    def marked(x):
        with jax.named_scope("granjax_marker_scope"):
            return jnp.sin(x) * jnp.exp(-x) * 2.0

    def plain(fn, x):
        """JAX's own lowering of a new function that calls ``fn``, serialised."""
        return serialize_executable.serialize(jax.jit(lambda x: fn(x) + 1.0).lower(x).compile())[0]

    x = np.linspace(0.0, 1.0, 9)
    ours = np.asarray(_cache.Program("test-noloc", marked, ("test", "noloc"))(x))
    assert mlir.source_info_to_location is original
    (path,) = (tmp_path / "programs").glob("test-noloc-*.bin")
    blob = path.read_bytes()
    assert b"granjax_marker_scope" not in blob  # (the file's name is there once: the pickled
    # Python side of the executable names the function traced, "marked at .../test_cache.py")
    np.testing.assert_array_equal(ours, np.asarray(jax.jit(marked)(x)))
    after = plain(marked, x)  # the control: JAX's own lowering writes both into its executable
    assert b"granjax_marker_scope/sin" in after and after.count(b"test_cache.py") > 1

    def broken(x):
        raise ValueError("raised while tracing")

    with pytest.raises(ValueError, match="raised while tracing"):
        _cache.Program("test-noloc-broken", broken, ("test", "broken"))(x)
    assert mlir.source_info_to_location is original
    assert b"granjax_marker_scope/sin" in plain(marked, x + 1.0)
