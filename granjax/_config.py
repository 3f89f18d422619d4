"""Numerical configuration applied once, when granjax is imported.

granjax computes in float64: JAX's ``jax_enable_x64`` flag is switched on before any array is
created by the package. If JAX is already imported the flag is set directly; if not, the
environment variable ``JAX_ENABLE_X64=1`` is set for this process (JAX reads it when it is
imported, so ``import granjax`` stays free of JAX's import cost until a model is used; child
processes inherit it). Set ``GRANJAX_NO_X64=1`` before importing to leave JAX's default
(float32) untouched; every model function still accepts float32 inputs and then computes in
float32.
"""

import os
import sys

X64 = os.environ.get("GRANJAX_NO_X64", "") not in ("1", "true", "yes")

if X64:
    if "jax" in sys.modules:
        sys.modules["jax"].config.update("jax_enable_x64", True)
    else:
        os.environ.setdefault("JAX_ENABLE_X64", "1")


def ensure() -> None:
    """Apply the setting now (called by the JAX-using modules when they are imported)."""
    if X64:
        import jax

        if not jax.config.jax_enable_x64:
            jax.config.update("jax_enable_x64", True)
