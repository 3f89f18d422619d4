"""Scenes: one experiment in a TOML file (kind, tables, units, options, parameters), fitted end to end.

A minimal Couette scene::

    scene = "couette"
    fidelity = "auto"                 # one_sided | symmetric | coupled | auto
    [data.velocity]                   # n (layer from the moving wall) or y, v, optional v_err
    path = "velocity.csv"
    [data.density]                    # n (or y), rho, optional rho_err
    path = "density.csv"
    columns = { rho = "solid_fraction" }   # canonical name = name in the file
    [parameters]
    lam = { value = 2.0, min = 0.02, max = 200 }

Entry points: :func:`fit_scene`, :func:`simulate_scene`, :func:`compare_scene`,
:func:`validate_scene`, :func:`load_scene`; the CLI ``granjax`` wraps them. One pipeline for every
scene kind: each kind is a :class:`SceneKind` (``_kind.py``: its tables, keys, checks, plan,
fit, candidate models and figures) in a registry; the built-in ``couette`` and ``incline``
(``kinds/couette`` and ``kinds/incline``, each a package: its declaration and its ``_model``) are fitted by one driver
(``_driver.py``) on :mod:`granjax.fit`, and a package of its own adds a kind with
:func:`register_kind` (its fit may call :func:`granjax.fit.least_squares` and
:func:`result_of_fit`). Results are typed (``_result.py``). Schemas of the tables, of the
scene file and of result.json: ``granjax/schemas/*.json``.
"""

from ._api import compare_scene, fit_scene, simulate_scene, validate_scene
from ._kind import Candidate, SceneKind, TableSpec, kinds, register_kind, scene_kind, unregister_kind
from ._load import Scene, Table, load_scene
from ._result import (
    Cutoff,
    ErrorRule,
    Estimate,
    FidelityCount,
    FidelityFit,
    Frame,
    PosteriorSummary,
    Quantity,
    Record,
    SceneResult,
    Settings,
    SharedLambdaTest,
    Statistics,
    TableSummary,
)
from ._schemas import SCHEMA_NAMES, schema

__all__ = [
    "SCHEMA_NAMES",
    "Candidate",
    "Cutoff",
    "ErrorRule",
    "FidelityCount",
    "FidelityFit",
    "PosteriorSummary",
    "Record",
    "SceneKind",
    "TableSpec",
    "kinds",
    "register_kind",
    "result_of_fit",
    "scene_kind",
    "unregister_kind",
    "Estimate",
    "Frame",
    "Quantity",
    "Scene",
    "SceneResult",
    "Settings",
    "SharedLambdaTest",
    "Statistics",
    "Table",
    "TableSummary",
    "compare_scene",
    "fit_scene",
    "load_scene",
    "schema",
    "simulate_scene",
    "validate_scene",
]


def __getattr__(name):
    # result_of_fit lives with the result builders, which import the fit engine (JAX): loaded on
    # first use, so that ``granjax validate`` stays free of JAX
    if name == "result_of_fit":
        from ._build import result_of_fit

        return result_of_fit
    raise AttributeError(f"module 'granjax.scene' has no attribute {name!r}")
