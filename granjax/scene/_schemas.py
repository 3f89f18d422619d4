"""The JSON Schemas (draft 2020-12) of granjax's inputs and outputs.

One copy: the package data ``granjax/schemas/*.json`` (loaded here with ``importlib.resources``;
``data_schemas/`` at the repository root is a link to that folder). The scene schema defines the
table spec once (``$defs/table``).

Schemas: ``couette_velocity``, ``couette_density``, ``incline_flow``, ``h_stop``, ``h_start``,
``profile`` (one per built-in table kind: each describes one *row*; extra ``x-granjax`` keys give the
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

def table_kinds() -> dict:
    """Scene kind -> {table name in a scene file -> table kind (its row schema)}, of every
    registered kind (:mod:`granjax.scene._kind`)."""
    from ._kind import kinds

    return {name: {t: spec.kind for t, spec in k.tables.items()} for name, k in kinds().items()}


@functools.lru_cache(maxsize=None)
def schema(name: str) -> dict:
    """The JSON Schema ``name`` (see :data:`SCHEMA_NAMES`) as a dict: the package's file (the
    scene schema without the keys of plugin kinds: :func:`scene_schema` has them)."""
    if name not in SCHEMA_NAMES:
        raise KeyError(f"no schema {name!r}; known: {', '.join(SCHEMA_NAMES)}")
    text = resources.files("granjax").joinpath("schemas", f"{name}.json").read_text("utf-8")
    return json.loads(text)


def row_schema(table_kind: str) -> dict:
    """The row schema of a table kind: a built-in kind's package file, or the one a plugin
    kind's :class:`~granjax.scene.TableSpec` carries."""
    from ._kind import table_spec

    spec = table_spec(table_kind)
    return dict(spec.row_schema) if spec.row_schema is not None else schema(table_kind)


def scene_schema() -> dict:
    """The scene file's schema with every registered kind: the package's ``scene.json``, its
    ``scene`` enum, ``data`` tables, top-level keys and ``[options]`` extended by the plugin
    kinds' declarations (a built-in kind's keys are in the file already). Cached per state of
    the registry (:func:`granjax.scene._kind.version`)."""
    from ._kind import version

    return _scene_schema(version())


@functools.lru_cache(maxsize=8)
def _scene_schema(version: int) -> dict:
    import copy

    from ._kind import kinds

    s = copy.deepcopy(schema("scene"))
    props = s["properties"]
    for name, k in kinds().items():
        if name not in props["scene"]["enum"]:
            props["scene"]["enum"].append(name)
            props["scene"]["description"] += f"; {name} ({k.description})"
        for t in k.tables:
            props["data"]["properties"].setdefault(t, {"$ref": "#/$defs/table"})
        for key, frag in k.keys.items():
            if frag is not None:
                props.setdefault(key, dict(frag))
        for key, frag in k.options.items():
            if frag is not None:
                props["options"]["properties"].setdefault(key, dict(frag))
    return s


def validator(name: str):
    """A jsonschema validator of ``name`` (``"scene"``: of :func:`scene_schema`, per state of
    the registry)."""
    from ._kind import version

    return _validator(name, version() if name == "scene" else 0)


@functools.lru_cache(maxsize=32)
def _validator(name: str, version: int):
    import jsonschema

    s = _scene_schema(version) if name == "scene" else schema(name)
    return jsonschema.Draft202012Validator(s)
