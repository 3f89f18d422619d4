"""Every scene key, generated from the scene schema (``granjax/schemas/scene.json``).

Three users of the one walk over the schema, so that none of them can drift from what the
loader accepts:

* :func:`reference`: the markdown reference that ``granjax keys`` prints and ``docs/keys.md``
  holds (``python -m granjax.scene._keys --write`` regenerates that file; a test compares them);
* :func:`misplaced`: for an unknown key that is a valid key of another section, the message
  that names that section and the TOML to write (the loader's unknown-key problem);
* :func:`init_scene`: ``granjax init couette|incline TABLE``, a commented scene template built
  from a table's header line.

No JAX, no pandas: ``granjax keys`` and ``granjax init`` start as fast as ``validate``.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import os
import re
import textwrap
from pathlib import Path

from .._errors import DataError, OutputError
from .._text import safe
from ._schemas import schema, table_kinds

#: the built-in kinds' tables (``granjax keys`` and ``granjax init`` cover those: a plugin kind
#: documents its own)
TABLE_KINDS = {k: t for k, t in table_kinds().items() if k in ("couette", "incline")}

__all__ = ["reference", "misplaced", "init_scene", "read_header", "map_columns", "DOC"]

#: the generated reference in the repository (``python -m granjax.scene._keys --write``)
DOC = Path(__file__).resolve().parents[2] / "docs" / "keys.md"

#: placeholder of the keys a user names (tables by their $def's name, parameters, columns)
_NAME_OF = {"parameters": "<name>"}
_COLUMN = "<column>"


# --------------------------------------------------------------------------------------------
# the walk


@dataclasses.dataclass(frozen=True)
class Key:
    """One key of a section: ``path`` within the section (``("y", "column")`` for an inline
    table's key), its (resolved) schema, whether it is required."""

    path: tuple
    node: dict
    required: bool = False

    @property
    def name(self) -> str:
        return ".".join(self.path)


@dataclasses.dataclass(frozen=True)
class Section:
    """One TOML section: ``path`` (``()`` the top level, ``("data", "<table>")``), its
    description and keys (those of inline tables flattened to dotted keys)."""

    path: tuple
    description: str
    keys: tuple

    @property
    def label(self) -> str:
        return "top level" if not self.path else "[" + ".".join(self.path) + "]"


def _resolve(node: dict) -> dict:
    """``node`` with a local ``$ref`` (``#/$defs/...``) followed."""
    ref = node.get("$ref")
    if ref is None:
        return node
    target = schema("scene")
    for part in ref.lstrip("#/").split("/"):
        target = target[part]
    return _resolve(target)


def _object_branch(node: dict) -> dict | None:
    """The object schema with ``properties`` that ``node`` is, or offers in a ``oneOf``."""
    node = _resolve(node)
    if "properties" in node:
        return node
    for sub in node.get("oneOf", ()):
        sub = _resolve(sub)
        if "properties" in sub:
            return sub
    return None


def _keys(node: dict, prefix=()) -> list:
    """The keys of an object schema, inline tables (``y = { column = ... }``) and maps of inline
    tables (``keep = { <column> = { min = ... } }``) flattened to dotted keys after their parent."""
    out = []
    required = set(node.get("required", ()))
    for name, sub in node.get("properties", {}).items():
        sub = _resolve(sub)
        out.append(Key((*prefix, name), sub, name in required))
        if "properties" in sub:
            out += _keys(sub, (*prefix, name))
        extra = sub.get("additionalProperties")
        if isinstance(extra, dict) and "properties" in extra:
            out += _keys(extra, (*prefix, name, _COLUMN))
    return out


@functools.lru_cache(maxsize=None)
def sections() -> tuple:
    """Every section of a scene file, in the schema's order: the top level, then each top-level
    table (``[units]``, ``[options]``, ``[data]``, ``[parameters]``) followed by the sections
    below it (``[data.<table>]``: the $def its tables share; ``[parameters.<name>]``)."""
    root = schema("scene")
    top = [Key((k,), _resolve(v), k in root.get("required", ())) for k, v in root["properties"].items()
           if "properties" not in _resolve(v) and "additionalProperties" not in _resolve(v)]
    out = [Section((), root["description"], tuple(top))]
    for name, node in root["properties"].items():
        node = _resolve(node)
        if "properties" not in node and "additionalProperties" not in node:
            continue
        kids = {}  # the sections below this one: placeholder -> schema
        for sub in node.get("properties", {}).values():
            ref = sub.get("$ref", "")
            if ref.startswith("#/$defs/"):
                kids.setdefault(f"<{ref.rsplit('/', 1)[1]}>", _resolve(sub))
        extra = node.get("additionalProperties")
        if isinstance(extra, dict) and _object_branch(extra) is not None:
            kids[_NAME_OF.get(name, _COLUMN)] = _object_branch(extra)
        keys = [Key((k,), _resolve(v), False) for k, v in node.get("properties", {}).items()]
        if isinstance(extra, dict):
            keys.append(Key((_NAME_OF.get(name, _COLUMN),), _resolve(extra)))
        if kids:  # the keys of this section are sections of their own
            out.append(Section((name,), node.get("description", ""), tuple(keys)))
        else:
            out.append(Section((name,), node.get("description", ""), tuple(_keys(node))))
        for placeholder, sub in kids.items():
            out.append(Section((name, placeholder), sub.get("description", ""), tuple(_keys(sub))))
    return tuple(out)


# --------------------------------------------------------------------------------------------
# text of one key


_BARE = re.compile(r"[A-Za-z0-9_-]+")


def toml_string(text: str) -> str:
    """``text`` as a TOML basic string (control characters escaped, the rest kept)."""
    body = str(text).replace("\\", "\\\\").replace('"', '\\"')
    body = re.sub(r"[\x00-\x1f\x7f]", lambda m: f"\\u{ord(m.group(0)):04x}", body)
    return f'"{body}"'


def toml_value(value) -> str:
    """A TOML value (inline tables and arrays on one line)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, dict):
        items = ", ".join(f"{k if _BARE.fullmatch(str(k)) else toml_string(k)} = {toml_value(v)}"
                          for k, v in value.items())
        return "{ " + items + " }" if items else "{}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return toml_string(value)


def _num(x) -> str:
    return repr(x) if isinstance(x, float) and not x.is_integer() else str(int(x))


def _range(node: dict) -> str:
    lo = (("[", node["minimum"]) if "minimum" in node else
          ("(", node["exclusiveMinimum"]) if "exclusiveMinimum" in node else None)
    hi = (("]", node["maximum"]) if "maximum" in node else
          (")", node["exclusiveMaximum"]) if "exclusiveMaximum" in node else None)
    if lo and hi:
        return f" in {lo[0]}{_num(lo[1])}, {_num(hi[1])}{hi[0]}"
    if lo:
        return f" {'>=' if lo[0] == '[' else '>'} {_num(lo[1])}"
    if hi:
        return f" {'<=' if hi[0] == ']' else '<'} {_num(hi[1])}"
    return ""


def kind_text(node: dict, code=lambda s: s) -> str:
    """What a key takes: its allowed values, type, range (``code`` quotes values)."""
    node = _resolve(node)
    if "const" in node:
        return code(toml_value(node["const"]))
    if "enum" in node:
        return " | ".join(code(toml_value(v)) for v in node["enum"])
    for many in ("oneOf", "anyOf"):
        if many in node:
            return " or ".join(kind_text(n, code) for n in node[many])
    t = node.get("type")
    if isinstance(t, list):
        return " or ".join(t)
    if t == "boolean":
        return f"{code('true')} | {code('false')}"
    if t == "string":
        return "string" + (" (not empty)" if node.get("minLength") else "")
    if t in ("number", "integer"):
        return ("whole number" if node.get("multipleOf") == 1 else t) + _range(node)
    if t == "array":
        return ("list of " if not node.get("minItems") else "list (not empty) of ") + kind_text(node["items"], code)
    if t == "object":
        if "properties" in node:
            return "table { " + ", ".join(node["properties"]) + " }"
        extra = node.get("additionalProperties")
        if isinstance(extra, dict):
            return f"table of {_COLUMN} = {kind_text(extra, code)}"
        return "table"
    return "any value"


def key_text(key: Key, code=lambda s: s, example=True) -> str:
    """One key on one line: name, required, what it takes, default, example, meaning."""
    node = key.node
    parts = [kind_text(node, code)]
    if "default" in node:
        parts.append("default " + code(toml_value(node["default"])))
    if "examples" in node and example:
        parts.append("e.g. " + code(f"{key.path[-1]} = {toml_value(node['examples'][0])}"))
    text = "; ".join(parts)
    desc = node.get("description", "").strip()
    if desc:
        text += ". " + _sentence(desc)
    return f"{code(key.name)}{' (required)' if key.required else ''}: {text}"


def _sentence(text: str) -> str:
    """``text`` as a sentence: capital first letter, one full stop."""
    text = text.strip()
    return text[:1].upper() + text[1:].rstrip(".") + "."


def _columns_text(kind: str) -> str:
    """The columns of a table kind, from its row schema: required, one-of, optional."""
    s = schema(kind)
    either = s.get("x-one-of-columns", ())
    required = [c for c in s.get("required", ()) if c not in either]
    parts = [f"`{c}`" for c in required]
    if either:
        parts.insert(0, " or ".join(f"`{c}`" for c in either))
    parts += [f"[`{c}`]" for c in s["properties"] if c not in required and c not in either]
    return ", ".join(parts)


# --------------------------------------------------------------------------------------------
# the reference


def reference() -> str:
    """The markdown reference of every scene key (``granjax keys``; ``docs/keys.md``)."""
    code = lambda s: f"`{s}`"  # noqa: E731
    lines = ["# Scene file keys", "",
             "<!-- Generated from granjax/schemas/scene.json by `python -m granjax.scene._keys --write`; "
             "do not edit by hand. -->", "",
             "Every key of a granjax scene file (TOML), generated from its JSON Schema "
             "`granjax/schemas/scene.json` (also `data_schemas/scene.json`). `granjax keys` prints "
             "this text; `granjax init couette|incline TABLE` writes a commented scene template from "
             "a table's header; `granjax validate SCENE` checks a scene and its tables. A table value "
             "is written inline, `{ key = value }`, or as a `[section]`; a key in the wrong section is "
             "an error that names the section it belongs in.", ""]
    for sec in sections():
        lines += [f"## {'Top level' if not sec.path else '`' + sec.label + '`'}", ""]
        if sec.description:
            lines += [_sentence(sec.description), ""]
        for key in sec.keys:
            if sec.path == ("data",) and key.path[0] in _TABLE_KIND:
                kind = _TABLE_KIND[key.path[0]]
                lines.append(f"- `{key.name}`: a [data.{key.name}] section ({_SCENE_OF[key.name]} "
                             f"scenes). {schema(kind)['title']}: columns {_columns_text(kind)}.")
            elif sec.path and key.path[0].startswith("<") and not sec.path[-1].startswith("<"):
                below = f"[{'.'.join((*sec.path, key.name))}]"
                lines.append(f"- `{key.name}`: {kind_text(key.node, code)} (the keys of {below} below).")
            else:
                lines.append("- " + key_text(key, code))
        lines.append("")
    lines += ["## Columns of the tables", "",
              "Each table's file has these columns (canonical names; map others with `columns`, give "
              "one value for every row with `constants`); other columns are allowed and ignored.", ""]
    for scene_kind, tables in TABLE_KINDS.items():
        for table, kind in tables.items():
            s = schema(kind)
            lines.append(f"- [data.{table}] ({scene_kind}): {s['title']}.")
            either = s.get("x-one-of-columns", ())
            for col, node in s["properties"].items():
                need = ("" if col in s.get("required", ()) else
                        f" (one of {', '.join(either)})" if col in either else " (optional)")
                desc = node.get("description", "")
                lines.append(f"  - `{col}`{need}: {kind_text(node, code)}" + (f". {_sentence(desc)}" if desc else ""))
    return "\n".join(_quote_placeholders(ln) for ln in lines).rstrip("\n") + "\n"


_PLACEHOLDER = re.compile(r"\[?[\w.]*<\w+>[\w.<>]*\]?")


def _quote_placeholders(line: str) -> str:
    """``<table>``-like placeholders outside code spans put in one (markdown would take them
    for HTML tags)."""
    parts = line.split("`")
    for i in range(0, len(parts), 2):
        parts[i] = _PLACEHOLDER.sub(lambda m: f"`{m.group(0)}`", parts[i])
    return "`".join(parts)


_TABLE_KIND = {t: k for tables in TABLE_KINDS.values() for t, k in tables.items()}
_SCENE_OF = {t: s for s, tables in TABLE_KINDS.items() for t in tables}


# --------------------------------------------------------------------------------------------
# misplaced keys


@functools.lru_cache(maxsize=None)
def _places() -> dict:
    """Key name -> ``(container path, schema)`` of every place it may be written."""
    out: dict = {}
    for sec in sections():
        for key in sec.keys:
            if key.path[-1].startswith("<"):
                continue
            out.setdefault(key.path[-1], []).append(((*sec.path, *key.path[:-1]), key.node))
    return out


def _matches(pattern: tuple, path: tuple) -> bool:
    return len(pattern) == len(path) and all(p == q or p.startswith("<") for p, q in zip(pattern, path))


def _valid(value, node: dict) -> bool:
    import jsonschema

    return jsonschema.Draft202012Validator({**node, "$defs": schema("scene")["$defs"]}).is_valid(value)


@functools.lru_cache(maxsize=None)
def _parameter_names() -> frozenset:
    """The parameter names of the built-in kinds, every option's (``xi[<angle>]`` for the
    indexed ones): what :func:`is_parameter` knows."""
    from .kinds.couette._model import parameter_names
    from .kinds.incline._model import InclineModel

    names = set()
    for link in ("shared", "separate"):
        names |= set(parameter_names(("velocity", "density"), link)) | set(parameter_names(("density",), link))
    for family in ("rational", "exponential", "power"):
        for law in ("free", "tied"):
            names |= set(InclineModel(family=family, convention="gh", g=1.0, angle_factor="sqrt_sin",
                                      tables=tuple(TABLE_KINDS["incline"]), flow_rule="offset",
                                      h_start_law=law, angles=("<angle>",), profiles=("<profile>",),
                                      base_slip=True).names)
    return frozenset(names)


def is_parameter(key: str) -> bool:
    """Whether ``key`` is a model parameter of a built-in kind (``lam``, ``beta``, ``xi[26]``)."""
    names = _parameter_names()
    indexed = {n.split("[", 1)[0] for n in names if "[" in n}
    return key in names or (key.endswith("]") and key.split("[", 1)[0] in indexed)


def _parameter_node() -> dict:
    """The schema of one ``[parameters]`` entry (a number, or a table { value, min, max, vary })."""
    return next(k.node for s in sections() if s.path == ("parameters",) for k in s.keys)


def misplaced(key, value, where) -> str | None:
    """The message for an unknown ``key`` (given ``value``) at ``where`` (the path of the table
    it is in, ``()`` the top level) when it is a key of another section: which section, and the
    TOML line to write there; None when no section has such a key.

    Where several sections have it, those whose schema the value fits are named (``velocity =
    { path = ... }`` at the top level is a table of [data], not the unit of [units])."""
    where = tuple(str(w) for w in where)
    homes = [(c, n) for c, n in _places().get(str(key), ()) if not _matches(c, where)]
    if not homes and where[:1] != ("parameters",) and is_parameter(str(key)):
        homes = [(("parameters",), _parameter_node())]
    if not homes:
        return None
    fitting = [(c, n) for c, n in homes if _valid(value, n)]
    homes = fitting or homes
    line = toml_value(value)
    if len(line) > 60:
        line = "..."
    hints, labels = [], []
    for container, _ in homes:
        # a placeholder the unknown key's own path fills: [data.<table>] seen from data.velocity.y
        container = tuple(where[i] if p.startswith("<") and i < len(where) and where[:i] == container[:i]
                          else p for i, p in enumerate(container))
        if not container:
            labels.append("at the top level")
            hints.append(f"`{safe(key)} = {safe(line)}` above the first [section] line")
        else:
            section = ".".join(container[:2])
            labels.append(f"in [{'.'.join(safe(c) for c in container)}]")
            dotted = ".".join((*container[2:], str(key)))
            hints.append(f"`{safe(dotted)} = {safe(line)}` below the `[{safe(section)}]` line")
    full = ".".join((*where, str(key)))
    here = "at the top level" if not where else f"in [{'.'.join(safe(w) for w in where)}]"
    return (f"key {safe(full)!r} belongs {' or '.join(dict.fromkeys(labels))}, not {here}: write "
            + "; or ".join(hints))


# --------------------------------------------------------------------------------------------
# granjax init


def read_header(path) -> tuple[list, str]:
    """``(column names, format)`` of a CSV/TSV table from its header line only (the first line
    that is neither blank nor a ``#`` comment): the delimiter is the most frequent of ``,``,
    ``;`` and tab in that line, ``,`` on a tie (format ``csv``, ``csv;`` or ``tsv``); a UTF-8
    BOM is dropped. The loader's file checks apply (a regular file, UTF-8 text, names unique and
    not empty)."""
    from ._load import Problems
    from ._tables import LIMITS, _check_header, _decode, check_readable_file

    path = Path(path)
    probs = Problems(str(path))
    if path.suffix.lower() in (".parquet", ".pq"):
        raise DataError(f"{safe(path, 200)}: granjax init reads the header of a CSV or TSV table, not "
                        "Parquet; write the scene by hand (granjax keys lists every key).")
    if check_readable_file(path, probs, what="table") is None:
        raise DataError(probs.items[0] + ".")
    try:
        with open(path, "rb") as f:
            head = f.read(LIMITS.header_bytes + 1)
    except OSError as exc:
        raise DataError(f"{safe(path, 200)}: table cannot be read ({safe(exc.strerror or exc)}).") from None
    if len(head) > LIMITS.header_bytes:  # whole lines only (a character cut in two is not text)
        cut = max(head.rfind(b"\n"), head.rfind(b"\r"))
        if cut < 0:
            raise DataError(f"{safe(path, 200)}: no line break in its first {LIMITS.header_bytes // 1024} "
                            "KiB: the header line is longer than granjax reads (is it a CSV table?).")
        head = head[:cut]
    text = _decode(head, str(path), probs)
    if text is None:
        raise DataError(probs.items[0] + ".")
    line = next((ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")), None)
    if line is None:
        raise DataError(f"{safe(path, 200)}: table is empty (no header line).")
    counts = {d: line.count(d) for d in (",", ";", "\t")}  # a tie: the first
    delimiter = max(counts, key=lambda d: counts[d]) if any(counts.values()) else ","
    names = [c.strip() for c in next(csv.reader([line], delimiter=delimiter, skipinitialspace=True))]
    while names and not names[-1]:
        names.pop()
    if not _check_header(names, str(path), probs):
        raise DataError(probs.items[0] + ".")
    return names, {"\t": "tsv", ";": "csv;", ",": "csv"}[delimiter]


#: other names of the canonical columns (after :func:`_norm`), per scene kind
_IDS = ("profile", "run", "run_id", "id", "series")
#: names of an incline flow table's u column that say it is the surface velocity (the template
#: then says ``velocity = "surface"``)
_SURFACE = ("u_surf", "u_surface", "surface_u", "surf_u", "u_top", "u_fs", "surface_velocity", "v_surf",
            "v_surface", "surface_speed")
_SYNONYMS = {
    "couette": {"n": ("layer", "layers", "layer_index", "layer_n"),
                "y": ("depth", "distance", "dist", "position", "pos"),
                "v": ("u", "vx", "v_x", "velocity", "vel", "speed"),
                "rho": ("solid_fraction", "phi", "density", "packing_fraction", "volume_fraction", "nu"),
                "profile_id": _IDS},
    "incline": {"theta_deg": ("angle", "slope", "inclination", "incline", "theta_degrees"),
                "h": ("thickness", "depth", "layer_thickness"),
                "u": ("u_mean", "mean_u", "u_avg", "u_bar", "ubar", "mean_velocity") + _SURFACE,
                "z": ("height", "elevation"),
                "v": ("vx", "v_x", "velocity", "vel", "speed"),
                "h_stop": ("hstop",), "h_start": ("hstart",),
                "profile_id": _IDS},
}
_UNIT_TAIL = re.compile(r"(_(um|mm|cm|m|d|deg|degrees|s|mm_s|cm_s|m_s|mms|ms))+$")
#: an error column: ``<value>_err`` (``_sigma``, ``_std``, ...), ``sigma_<value>``, ``dv``
_ERROR = re.compile(r"(?P<a>.+?)_(err|error|sigma|std|sd|unc|stderr|se)"
                    r"|(sigma|err|std|delta)_(?P<b>.+)|d(?P<c>v|u|rho)")


def _norm(name: str) -> str:
    """A column name compared: lower case, units in brackets and unit endings (``_mm``,
    ``_mm_s``, ``_deg``) dropped, other characters as ``_``: ``"Depth (mm)"`` -> ``"depth"``."""
    s = re.sub(r"[(\[{].*?[)\]}]", "", name.strip().lower())
    s = re.sub(r"[^0-9a-z]+", "_", s).strip("_")
    return _UNIT_TAIL.sub("", s) or s


def _columns_of(scene_kind: str) -> list:
    """The canonical columns of every table of a scene kind, in their schemas' order."""
    out = []
    for kind in TABLE_KINDS[scene_kind].values():
        out += [c for c in schema(kind)["properties"] if c not in out]
    return out


def map_columns(scene_kind: str, names) -> tuple[dict, list]:
    """``({canonical: name in the file}, [names not recognised])``: each file column is the
    canonical column of the same name (compared by :func:`_norm`), else one of its other names,
    else the error column of a recognised value column (``u_err``, ``sigma_v``, ``dv``); each
    canonical column is taken once, by the first file column that fits."""
    known = _columns_of(scene_kind)
    by_norm = {_norm(c): c for c in known}
    synonyms = {s: c for c, names_ in _SYNONYMS[scene_kind].items() for s in names_}
    mapped: dict = {}

    def canonical(n):
        n = _UNIT_TAIL.sub("", n) or n  # u_m_s_err: the value column u_m_s
        c = by_norm.get(n) or synonyms.get(n)
        return c if c in known else None

    for rule in ("exact", "synonym", "error"):
        for name in names:
            if name in mapped.values():
                continue
            n = _norm(name)
            if rule == "exact":
                c = by_norm.get(n)
            elif rule == "synonym":
                c = synonyms.get(n)
            else:
                m = _ERROR.fullmatch(n)
                base = canonical(next(g for g in m.group("a", "b", "c") if g)) if m else None
                c = f"{base}_err" if base else None
            if c in known and c not in mapped:
                mapped[c] = name
    return mapped, [n for n in names if n not in mapped.values()]


def _markers(scene_kind: str) -> dict:
    """Table -> the required columns that no other table of the scene kind requires (``v`` for
    a Couette velocity table, ``z`` and ``v`` for an incline profile): those say a file is it."""
    req = {t: set(schema(k).get("required", ())) for t, k in TABLE_KINDS[scene_kind].items()}
    return {t: r - set().union(*(q for u, q in req.items() if u != t)) for t, r in req.items()}


_LENGTH_COLUMNS = ("y", "h", "z", "h_stop", "h_start")
_VELOCITY_COLUMNS = ("v", "u", "v_err", "u_err")


def surface_velocity(mapped: dict) -> bool:
    """Whether the file's column taken as an incline flow table's ``u`` names a surface
    velocity (``u_surf``, ``u_surface (m/s)``)."""
    return "u" in mapped and _norm(mapped["u"]) in _SURFACE


def _unit_hints(mapped: dict) -> dict:
    """The units that the file's column names carry (``depth_mm``, ``u (mm/s)``): ``{"length":
    "mm", "velocity": "mm/s"}`` (the template writes them, saying where they come from)."""
    found = {}
    for canon, name in mapped.items():
        low = name.lower()
        m = re.search(r"(?<![a-z])(um|mm|cm|m)(?:[ _]?(?:/|per[ _]?)s|_s)(?![a-z])", low)
        if canon in _VELOCITY_COLUMNS and m:
            found.setdefault("velocity", f"{m.group(1)}/s")
        m = re.search(r"(?<![a-z])(um|mm|cm|m)(?![a-z/])", low)
        if canon in _LENGTH_COLUMNS and m:
            found.setdefault("length", m.group(1))
    return dict(sorted(found.items()))


def _comment(text: str, width: int = 98) -> list:
    return textwrap.wrap(text, width, initial_indent="# ", subsequent_indent="#   ",
                         break_long_words=False, break_on_hyphens=False)


def _commented_key(key: Key) -> list:
    """The key's meaning and the key itself, commented out (its default, else its example)."""
    node = key.node
    value = node["default"] if "default" in node else (node.get("examples") or [None])[0]
    if value is None:
        value = node["enum"][0] if "enum" in node else ""
    return _comment(key_text(key, example=False)) + [f"# {key.name} = {toml_value(value)}"]


def init_scene(scene_kind: str, table, out=None) -> str:
    """A commented TOML scene of kind ``scene_kind`` that loads ``table``, built from its header
    line (:func:`read_header`, :func:`map_columns`): the tables its columns make, their aliases,
    every optional key commented out with its meaning. With ``out`` the text is also written
    there, a new file (never over an existing one), and the table's path is relative to it."""
    from .kinds.couette._model import parameter_names
    from .kinds.incline._model import LENGTH_PARAM, InclineModel
    from ._kind import scene_kind as kind_of
    from ._load import TABLE_KEY_KINDS, kind_keys, kind_options

    if scene_kind not in TABLE_KINDS:
        raise DataError(f"init: unknown scene kind {safe(scene_kind)!r}; the kinds are "
                        f"{' and '.join(TABLE_KINDS)}.")
    table = Path(table)
    names, fmt = read_header(table)
    mapped, _ = map_columns(scene_kind, names)
    markers = _markers(scene_kind)
    tables = [t for t in TABLE_KINDS[scene_kind] if all(c in mapped for c in markers[t])]
    if not tables:
        wanted = "; ".join(f"{t}: {', '.join(sorted(m))}" for t, m in markers.items())
        raise DataError(f"{safe(table, 200)}: no column of its header ({', '.join(safe(n) for n in names)}) "
                        f"says which {scene_kind} table it is ({wanted}); rename a column, or write the "
                        "scene by hand (granjax keys).")
    base = Path(out).resolve().parent if out is not None else Path.cwd()
    try:
        rel = os.path.relpath(table.resolve(), base)
    except ValueError:  # another drive (Windows)
        rel = str(table.resolve())
    by_ending = ("tsv" if table.suffix.lower() in (".tsv", ".tab") else "csv")
    other = {k for o, keys in kind_keys().items() if o != scene_kind for k in keys}
    other |= {k for o, keys in kind_options().items() if o != scene_kind for k in keys}
    skip = {"couette": {"g"}, "incline": {"y"}}[scene_kind]  # refused by the loader for the kind

    lines = [f"# granjax scene ({scene_kind}) for the table {safe(table.name)}, written by "
             f"`granjax init {scene_kind} {safe(table.name)}`.",
             "# Check it with `granjax validate <this file>`. Every key: `granjax keys` (docs/keys.md).",
             "# Optional keys are commented out with their meaning; the value shown is the default",
             "# (or an example where a key has none). Paths are relative to this file's folder.",
             "#", f"# Columns of {safe(table.name)}:"]
    def columns_of(t):  # the canonical columns of table t, profile_id where it takes one
        return tuple(schema(TABLE_KINDS[scene_kind][t])["properties"])

    unused = []
    for name in names:
        canon = next((c for c, n in mapped.items() if n == name), None)
        used = canon is not None and any(canon in columns_of(t) for t in tables)
        unused += [] if used else [name]
        lines.append(f"#   {safe(name)} -> {canon}" if used else
                     f"#   {safe(name)}: not used (read as {canon}, which the tables below do not take)" if canon else
                     f"#   {safe(name)}: not used (not recognised; if it is one, map it with columns = "
                     f"{{ <canonical> = {toml_string(safe(name))} }})")
    lines.append("")
    hints = _unit_hints(mapped)
    # Couette positions in a length unit become layers only with the bead diameter
    needs_bead = (scene_kind == "couette" and hints.get("length", "d") != "d" and "y" in mapped
                  and "n" not in mapped)
    secs = {s.path: s for s in sections()}
    for key in secs[()].keys:
        if key.name == "scene":
            lines += _comment(key_text(key)) + [f"scene = {toml_string(scene_kind)}", ""]
        elif key.name not in other:
            lines += _commented_key(key)
    for name in ("units", "options"):
        lines += ["", f"[{name}]"] + _comment(_sentence(secs[(name,)].description))
        if name == "units" and hints:
            lines += _comment("The column names suggest " + ", ".join(f"{k} = {toml_string(v)}" for k, v in
                                                                      hints.items()) + " (written below; change "
                              "them if the columns are in other units).")
        for key in secs[(name,)].keys:
            if key.name in other or key.name in skip:
                continue
            if name == "units" and key.name in hints:
                lines += _comment(key_text(key, example=False)) + [f"{key.name} = {toml_string(hints[key.name])}"]
            elif name == "units" and key.name == "bead_diameter" and needs_bead:
                lines += _comment(key_text(key, example=False))
                lines += _comment(f"REQUIRED: the positions y are in {hints['length']}: give the bead diameter "
                                  f"in {hints['length']} (n = y / bead_diameter; granjax validate refuses the "
                                  "scene without it).")
                lines.append("# bead_diameter = <the bead diameter>")
            else:
                lines += _commented_key(key)
    table_keys = [k for k in secs[("data", "<table>")].keys if len(k.path) == 1 and k.name not in skip]
    for t in tables:
        lines.append("")
        kind = TABLE_KINDS[scene_kind][t]
        cols = columns_of(t)
        aliases = {c: n for c, n in mapped.items() if c in cols and c != n}
        surface = kind in TABLE_KEY_KINDS["velocity"] and surface_velocity(mapped)
        s = schema(kind)
        lines += [f"[data.{t}]"] + _comment(f"{s['title']}: columns {_columns_text(kind).replace('`', '')}.")
        either = s.get("x-one-of-columns", ())
        missing = [c for c in s.get("required", ()) if c not in mapped]
        if either and not any(c in mapped for c in either):
            missing.append(" or ".join(either))
        for c in missing:
            how = ("map one of the file's columns with columns = { %s = \"<name in the file>\" }" % c.split()[0]
                   if c not in ("theta_deg", "h") else
                   f"map it with columns, or give its one value with constants = {{ {c} = <value> }}")
            lines += _comment(f"REQUIRED: no column of {safe(table.name)} was recognised as {c}: {how}.")
        for key in table_keys:
            if kind not in TABLE_KEY_KINDS.get(key.name, (kind,)):
                continue
            if key.name == "path":
                lines += _comment(key_text(key)) + [f"path = {toml_string(rel)}"]
            elif key.name == "format" and fmt != by_ending:
                lines += _comment(key_text(key)) + [f"format = {toml_string(fmt)}"]
            elif key.name == "columns" and aliases:
                lines += _comment(key_text(key)) + [f"columns = {toml_value(aliases)}"]
            elif key.name == "velocity" and surface:
                lines += _comment(key_text(key, example=False))
                lines += _comment(f"The column {safe(mapped['u'])} names a surface velocity:")
                lines.append('velocity = "surface"')
            elif key.name == "constants":
                example = {c: v for c, v in (key.node.get("examples") or [{}])[0].items() if c in cols}
                example = example or {kind_of(scene_kind).tables[t].error: 0.01}
                lines += _comment(key_text(key, example=False)) + [f"# constants = {toml_value(example)}"]
            else:
                lines += _commented_key(key)
    profiles = "profile_id" in mapped and any("profile_id" in columns_of(t) for t in tables)
    per_run = [n for n in unused if profiles and mapped["profile_id"] != n]
    if per_run:
        x_key = next(k for k in secs[("plot",)].keys if k.name == "x")
        lines += ["", "# [plot]"] + _comment(_sentence(secs[("plot",)].description))
        lines += _comment(key_text(x_key, example=False) + " Columns of "
                          f"{safe(table.name)} not used above: {', '.join(safe(n) for n in per_run)}.")
        lines.append(f"# x = {toml_string(safe(per_run[0]))}")
    lines.append("")
    if scene_kind == "couette":
        params = parameter_names(tables)
    else:
        params = list(InclineModel(family="rational", convention="gh", g=1.0, angle_factor="sqrt_sin",
                                   tables=tuple(tables), angles=("<angle>",)).names)
    lines += ["[parameters]"] + _comment(_sentence(secs[("parameters",)].description) + " With the "
                                         f"default options these tables bring: {', '.join(params)}.")
    lines += ["# <name> = 2.0                                      # a start value",
              "# <name> = { value = 2.0, min = 0.5, max = 20.0 }   # a start value within bounds",
              "# <name> = { value = 2.0, vary = false }            # held at that value"]
    if scene_kind == "incline" and "flow" in tables and not {"h_stop", "h_start"} & set(tables):
        lp = LENGTH_PARAM["rational"]
        lines += _comment(f"A flow table without an h_stop table constrains only beta/{lp}: {lp} is held "
                          "fixed (set its value, or add an h_stop table and drop this line).")
        lines.append(f"{lp} = {{ value = 1.0, vary = false }}")
    text = "\n".join(lines).rstrip("\n") + "\n"
    if out is not None:
        _write_new(Path(out), text)
    return text


def _write_new(path: Path, text: str) -> None:
    """Write ``text`` to a new file ``path``; an existing one is never replaced (OutputError)."""
    try:
        with open(path, "x", encoding="utf-8") as f:
            f.write(text)
    except FileExistsError:
        raise OutputError(f"--out {safe(path, 200)} exists; granjax init never overwrites a file "
                          "(name a new one).") from None
    except OSError as exc:
        raise OutputError(f"--out {safe(path, 200)} cannot be written ({safe(exc.strerror or exc)}).") from None


def main(argv=None) -> int:
    """``python -m granjax.scene._keys [--write | --check]``: print the reference, write it to
    docs/keys.md, or exit 1 if docs/keys.md differs from it."""
    import argparse
    import sys

    p = argparse.ArgumentParser(prog="python -m granjax.scene._keys", description=main.__doc__)
    p.add_argument("--write", action="store_true", help=f"write {DOC}")
    p.add_argument("--check", action="store_true", help=f"exit 1 if {DOC} is not the generated text")
    args = p.parse_args(argv)
    text = reference()
    if args.write:
        DOC.write_text(text, encoding="utf-8")
        print(f"wrote {DOC}")
    elif args.check:
        same = DOC.is_file() and DOC.read_text(encoding="utf-8") == text
        print(f"{DOC} is {'up to date' if same else 'out of date: run python -m granjax.scene._keys --write'}")
        return 0 if same else 1
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
