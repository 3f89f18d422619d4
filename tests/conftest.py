"""Test-session settings: one program cache of the session's own (see pytest_configure), Agg,
and compiled programs dropped before a worker runs out of memory maps (pytest_runtest_teardown)."""

import os
import shutil
import tempfile
from pathlib import Path

import pytest

_SESSION_CACHE = "GRANJAX_TEST_SESSION_CACHE"  # the folder this session made (removed at its end)


def pytest_configure(config):
    if "GRANJAX_CACHE_DIR" not in os.environ:
        # One program cache for the whole session, in a folder of its own: the two workers and
        # the processes the tests start (CLI runs, notebooks, fit-many's workers) load what an
        # earlier test compiled, as a user's second run does, instead of each compiling every
        # program again. A test run writes nothing into the user's ~/.cache. No number depends
        # on it: a loaded program gives the compiled one's results bit for bit (tests/test_cache.py,
        # which also tests the cache in folders of its own; tests that need a cold process set
        # GRANJAX_CACHE_DIR=off themselves). The workers inherit the controller's environment.
        folder = tempfile.mkdtemp(prefix="granjax-test-cache-")
        os.environ["GRANJAX_CACHE_DIR"] = os.environ[_SESSION_CACHE] = folder
    if "XDG_CONFIG_HOME" not in os.environ:
        # the program cache's key (granjax._cache) of the tests that switch the cache on lives
        # in a folder of the test session's own, not in the user's ~/.config
        os.environ["XDG_CONFIG_HOME"] = tempfile.mkdtemp(prefix="granjax-test-config-")
    os.environ.setdefault("MPLBACKEND", "Agg")


def pytest_unconfigure(config):
    folder = os.environ.get(_SESSION_CACHE)
    if folder and not hasattr(config, "workerinput"):  # the controller (or a run without xdist)
        shutil.rmtree(folder, ignore_errors=True)


def pytest_runtest_teardown(item, nextitem):
    # A worker process runs hundreds of tests that compile thousands of XLA programs, ~18 memory
    # maps each: without this it reaches vm.max_map_count (65,530) and dies with SIGSEGV inside
    # XLA (granjax._cache.trim_compiled explains; Program does the same before each compile).
    # Half the budget here leaves room for a test's own compiles that happen outside Program.
    # granjax drops only its own programs; the tests' own jax.jit calls fill JAX's caches, which
    # the test session (not the library) empties at the same moment
    from granjax._cache import trim_compiled

    if trim_compiled(0.5):
        import jax

        jax.clear_caches()


ROOT = Path(__file__).resolve().parents[1]
FITS = ROOT / "fits"


@pytest.fixture
def no_program_cache(monkeypatch):
    monkeypatch.setenv("GRANJAX_CACHE_DIR", "off")
