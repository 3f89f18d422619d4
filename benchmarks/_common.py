"""Shared helpers of the benchmarks: timing (medians), machine description, report pieces."""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

import jax


def block(x):
    return jax.block_until_ready(x)


def median_time(fn, *, repeats: int = 7, warmup: int = 1, min_time: float = 0.0) -> float:
    """Median wall time of ``fn()`` in seconds (results blocked on), after ``warmup`` calls.

    With ``min_time`` each sample loops ``fn`` until that long has passed and divides, so fast
    calls are not dominated by the clock's resolution.
    """
    for _ in range(warmup):
        block(fn())
    samples = []
    for _ in range(repeats):
        k = 0
        t0 = time.perf_counter()
        while True:
            block(fn())
            k += 1
            elapsed = time.perf_counter() - t0
            if elapsed >= min_time:
                break
        samples.append(elapsed / k)
    return statistics.median(samples)


def first_call_time(fn) -> float:
    t0 = time.perf_counter()
    block(fn())
    return time.perf_counter() - t0


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(pkg: str) -> str:
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return "not installed"


def machine() -> dict:
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "jax_backend": jax.default_backend(),
        "devices": ", ".join(str(d) for d in jax.devices()),
        **{pkg: _version(pkg) for pkg in ("jax", "jaxlib", "ml_dtypes", "numpy", "scipy", "lmfit", "optax")},
    }


@dataclass
class Section:
    """One section of RESULTS.md: a title, markdown lines, figure files, headline numbers."""

    title: str
    lines: list[str] = field(default_factory=list)
    figures: list[str] = field(default_factory=list)
    headline: dict = field(default_factory=dict)

    def table(self, header: list[str], rows: list[list]) -> None:
        self.lines.append("| " + " | ".join(header) + " |")
        self.lines.append("|" + "---|" * len(header))
        for r in rows:
            self.lines.append("| " + " | ".join(fmt(x) for x in r) + " |")
        self.lines.append("")

    def text(self, s: str) -> None:
        self.lines.append(s)
        self.lines.append("")

    def figure(self, fig, fig_dir: Path, name: str, dpi: int = 90) -> None:
        """Write the matplotlib figure ``fig`` as ``fig_dir/name``, close it, list it here."""
        import matplotlib.pyplot as plt

        fig.savefig(Path(fig_dir) / name, dpi=dpi)
        plt.close(fig)
        self.figures.append(name)


def fmt(x) -> str:
    if isinstance(x, float):
        if x != x:
            return "n/a"
        if x == 0:
            return "0"
        if abs(x) >= 1e4 or abs(x) < 1e-3:
            return f"{x:.2e}"
        return f"{x:.3g}"
    return str(x)


def fmt_time(t: float) -> str:
    if t != t:
        return "n/a"
    if t < 1e-3:
        return f"{t * 1e6:.1f} µs"
    if t < 1:
        return f"{t * 1e3:.2f} ms"
    return f"{t:.2f} s"
