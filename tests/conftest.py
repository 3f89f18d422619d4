"""Test-session settings: no persistent compiled-program cache (see pytest_configure), Agg, and
compiled programs dropped before a worker runs out of memory maps (pytest_runtest_teardown)."""

import os
from pathlib import Path

import pytest


def pytest_configure(config):
    if "GRANJAX_CACHE_DIR" not in os.environ:
        # No persistent program cache in the suite's processes (tests/test_cache.py tests it in
        # folders of its own): a test run writes nothing into the user's ~/.cache, and no test's
        # result depends on which worker filled a shared cache first. (This was first turned off
        # for worker crashes in jaxlib; their cause was the memory-map budget, see below.)
        os.environ["GRANJAX_CACHE_DIR"] = "off"
    if "XDG_CONFIG_HOME" not in os.environ:
        # the program cache's key (granjax._cache) of the tests that switch the cache on lives
        # in a folder of the test session's own, not in the user's ~/.config
        import tempfile

        os.environ["XDG_CONFIG_HOME"] = tempfile.mkdtemp(prefix="granjax-test-config-")
    os.environ.setdefault("MPLBACKEND", "Agg")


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
