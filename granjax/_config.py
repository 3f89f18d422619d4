"""Numerical configuration applied once, when granjax is imported.

granjax computes in float64: JAX's ``jax_enable_x64`` flag is switched on at import of
``granjax`` (before any array is created by the package). Set the environment variable
``GRANJAX_NO_X64=1`` before importing to leave JAX's default (float32) untouched; every model
function still accepts float32 inputs and then computes in float32.
"""

import os

import jax

if os.environ.get("GRANJAX_NO_X64", "") not in ("1", "true", "yes"):
    jax.config.update("jax_enable_x64", True)
