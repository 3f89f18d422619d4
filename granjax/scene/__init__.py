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
scene kind: the kinds are declarative specs (``_couette.py``, ``_incline.py``: parameters,
data blocks, a pure JAX model, derived quantities, curves), one driver (``_driver.py``) fits them
with :mod:`granjax.fit`, and the result is typed (``_result.py``). Schemas of the tables, of the
scene file and of result.json: ``granjax/schemas/*.json``.
"""

from ._api import compare_scene, fit_scene, simulate_scene, validate_scene
from ._load import Scene, Table, load_scene
from ._result import Estimate, Frame, Quantity, SceneResult, Statistics
from ._schemas import SCHEMA_NAMES, schema

__all__ = [
    "SCHEMA_NAMES",
    "Estimate",
    "Frame",
    "Quantity",
    "Scene",
    "SceneResult",
    "Statistics",
    "Table",
    "compare_scene",
    "fit_scene",
    "load_scene",
    "schema",
    "simulate_scene",
    "validate_scene",
]
