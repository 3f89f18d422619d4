"""granjax: a differentiable JAX implementation of the Tkachenko-Putkaradze mesoscopic model of
granular flows (Couette shear cells and inclined planes).

Submodules are imported on first use (``granjax.couette``, ``granjax.incline``, ``granjax.fit``,
``granjax.scene``, ``granjax.plot``), so that ``import granjax`` and the command line's help,
argument and schema errors start without JAX. Importing granjax makes JAX compute in float64
(``jax_enable_x64``; see ``granjax._config``).
"""

from __future__ import annotations

import importlib

from . import _config  # noqa: F401  (float64 before any array is made)
from ._errors import DataError, FitError, GranjaxError, NoSolutionError, OutputError, ParameterError
from ._status import Status

__version__ = "0.1.0"

_SUBMODULES = ("couette", "incline", "fit", "scene", "plot")
_FROM_SCENE = ("SceneResult", "compare_scene", "fit_scene", "load_scene", "simulate_scene", "validate_scene")

__all__ = ["DataError", "FitError", "GranjaxError", "NoSolutionError", "OutputError", "ParameterError", "Status",
           "enable_compilation_cache", "__version__", *_SUBMODULES, *_FROM_SCENE]


def __getattr__(name):
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    if name in _FROM_SCENE:
        return getattr(importlib.import_module(".scene", __name__), name)
    if name == "enable_compilation_cache":
        from ._cache import enable_compilation_cache

        return enable_compilation_cache
    raise AttributeError(f"module 'granjax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
