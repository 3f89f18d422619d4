"""Persistent JAX compilation cache for granjax's command line and demo.

JAX compiles every fit (the jitted Levenberg-Marquardt core with the scene's residuals) the first
time a process meets it; that costs seconds. With the persistent cache the compiled programs are
written to disk and a later process with the same scene kind and table sizes loads them instead.

Where: ``$GRANJAX_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/granjax/jax`` (default
``~/.cache/granjax/jax``). Set ``GRANJAX_CACHE_DIR=off`` (or ``0``/``none``/empty) to disable it.
The cache is safe to delete at any time.

The ``granjax`` CLI and ``python -m granjax.demo`` enable it; from Python call
:func:`enable_compilation_cache` yourself (granjax never changes JAX's global configuration on
import).
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir", "enable_compilation_cache"]

_OFF = {"", "0", "off", "none", "false", "no"}
_enabled: Path | None = None


def cache_dir() -> Path | None:
    """The cache directory that :func:`enable_compilation_cache` uses (None: disabled)."""
    env = os.environ.get("GRANJAX_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "granjax" / "jax"


def enable_compilation_cache() -> Path | None:
    """Turn on JAX's persistent compilation cache in :func:`cache_dir`; return it (or None).

    Every compiled program is cached (no minimum compile time or size). Failures to create the
    directory leave the cache off silently: caching is an optimisation, never an error.
    """
    global _enabled
    if _enabled is not None:
        return _enabled
    path = cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    import jax

    try:
        jax.config.update("jax_compilation_cache_dir", str(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        try:
            jax.config.update("jax_persistent_cache_enable_xla_caches", "all")
        except (AttributeError, ValueError, KeyError):  # older jax
            pass
    except (AttributeError, ValueError):
        return None
    _enabled = path
    return path
