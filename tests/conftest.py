"""Test-session settings: a compiled-program cache per xdist worker of the run, in a fresh folder
(so nothing leaks between runs)."""

import os
import tempfile
from pathlib import Path

import pytest


def pytest_configure(config):
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if os.environ.get("GRANJAX_TEST_CACHE") is None:
        # the controller makes the folder; workers inherit the variable from it
        os.environ["GRANJAX_TEST_CACHE"] = tempfile.mkdtemp(prefix="granjax-test-cache-")
    if worker is None or "GRANJAX_CACHE_DIR" not in os.environ:
        # one folder per xdist worker (its subprocesses share it): in three fresh-cache runs a
        # worker that loaded a batched program the other worker had serialised died in jaxlib's
        # deserialize_executable (SIGSEGV / abort, jaxlib 0.10.2; root cause not found, see
        # granjax/_cache.py). Each program then compiles once per worker.
        os.environ["GRANJAX_CACHE_DIR"] = str(Path(os.environ["GRANJAX_TEST_CACHE"]) / (worker or "main"))
    os.environ.setdefault("MPLBACKEND", "Agg")


ROOT = Path(__file__).resolve().parents[1]
FITS = ROOT / "fits"


@pytest.fixture
def no_program_cache(monkeypatch):
    monkeypatch.setenv("GRANJAX_CACHE_DIR", "off")
