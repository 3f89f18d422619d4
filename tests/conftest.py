"""Test-session settings: one compiled-program cache shared by every xdist worker of the run
(each program compiles once per session, in a fresh folder, so nothing leaks between runs)."""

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
        os.environ["GRANJAX_CACHE_DIR"] = os.environ["GRANJAX_TEST_CACHE"]
    os.environ.setdefault("MPLBACKEND", "Agg")


ROOT = Path(__file__).resolve().parents[1]
FITS = ROOT / "fits"


@pytest.fixture
def no_program_cache(monkeypatch):
    monkeypatch.setenv("GRANJAX_CACHE_DIR", "off")
