"""granjax: a differentiable JAX implementation of the Tkachenko-Putkaradze mesoscopic model of
granular flows (Couette shear cells and inclined planes).

Importing granjax enables float64 in JAX (see ``granjax._config``).
"""

from . import _config  # noqa: F401  (enables x64 first)
from ._errors import DataError, FitError, GranjaxError, NoSolutionError, ParameterError
from . import couette, incline  # noqa: E402  (one module per physical scene)
from . import fit  # noqa: E402
from .scene import (  # noqa: E402
    SceneResult,
    compare_scene,
    fit_scene,
    load_scene,
    simulate_scene,
    validate_scene,
)

__version__ = "0.1.0"

__all__ = [
    "DataError",
    "FitError",
    "GranjaxError",
    "NoSolutionError",
    "ParameterError",
    "SceneResult",
    "compare_scene",
    "couette",
    "fit",
    "fit_scene",
    "load_scene",
    "simulate_scene",
    "validate_scene",
    "incline",
    "__version__",
]
