"""The JSON Schemas (draft 2020-12) of granjax's inputs and outputs.

One copy: the package data ``granjax/schemas/*.json`` (loaded here with ``importlib.resources``;
``data_schemas/`` at the repository root is a link to that folder). The scene schema defines the
table spec once (``$defs/table``).

Schemas: ``couette_velocity``, ``couette_density``, ``incline_flow``, ``h_stop``, ``h_start``,
``profile`` (one per table kind: each describes one *row*; extra ``x-granjax`` keys give the
table-level rules: ``x-one-of-columns``, ``x-unique``, ``x-min-rows``), ``scene`` (the TOML scene
file) and ``result`` (``result.json``).
"""

from __future__ import annotations

import functools
import json
from importlib import resources

SCHEMA_NAMES = (
    "couette_velocity",
    "couette_density",
    "incline_flow",
    "h_stop",
    "h_start",
    "profile",
    "scene",
    "result",
)

#: table name in a scene file -> table-kind schema, per scene kind
TABLE_KINDS = {
    "couette": {"velocity": "couette_velocity", "density": "couette_density"},
    "incline": {"flow": "incline_flow", "h_stop": "h_stop", "h_start": "h_start", "profile": "profile"},
}


@functools.lru_cache(maxsize=None)
def schema(name: str) -> dict:
    """The JSON Schema ``name`` (see :data:`SCHEMA_NAMES`) as a dict."""
    if name not in SCHEMA_NAMES:
        raise KeyError(f"no schema {name!r}; known: {', '.join(SCHEMA_NAMES)}")
    text = resources.files("granjax").joinpath("schemas", f"{name}.json").read_text("utf-8")
    return json.loads(text)


@functools.lru_cache(maxsize=None)
def validator(name: str):
    import jsonschema

    s = schema(name)
    return jsonschema.Draft202012Validator(s)
