"""Test-session settings: no persistent compiled-program cache (see pytest_configure), Agg."""

import os
from pathlib import Path

import pytest


def pytest_configure(config):
    if "GRANJAX_CACHE_DIR" not in os.environ:
        # No persistent program cache in the suite's processes (tests/test_cache.py tests it in
        # folders of its own): in five fresh-clone runs a worker that had loaded serialised
        # executables died once per run in jaxlib 0.10.2 (SIGSEGV/abort in deserialize_executable,
        # once in a later XLA compile of the same process). Every process compiles what it needs.
        os.environ["GRANJAX_CACHE_DIR"] = "off"
    os.environ.setdefault("MPLBACKEND", "Agg")


ROOT = Path(__file__).resolve().parents[1]
FITS = ROOT / "fits"


@pytest.fixture
def no_program_cache(monkeypatch):
    monkeypatch.setenv("GRANJAX_CACHE_DIR", "off")
