"""Every scene key in one generated reference (granjax/scene/_keys.py): docs/keys.md is that text,
`granjax keys` prints it, every key of the schema has a description; a key in the wrong section
names the section it belongs in; `granjax init couette|incline TABLE` writes a commented scene
from a table's header that `granjax validate` accepts."""

import math
import re
import subprocess
import sys

import jsonschema
import pytest

from granjax import DataError
from granjax.cli import main
from granjax.scene import load_scene, schema
from granjax.scene._keys import DOC, map_columns, read_header, reference, sections
from granjax.scene._load import kind_keys, kind_options


def _nodes(node, path=()):
    """Every (path, schema) of the scene schema's keys, $defs included."""
    for name, sub in node.get("properties", {}).items():
        yield (*path, name), sub
        yield from _nodes(sub, (*path, name))
    extra = node.get("additionalProperties")
    if isinstance(extra, dict):
        for i, sub in enumerate(extra.get("oneOf", [extra])):
            yield from _nodes(sub, (*path, f"<{i}>"))


# --------------------------------------------------------------------------------------------
# the reference


def test_docs_keys_md_is_the_generated_reference():
    assert DOC.read_text(encoding="utf-8") == reference(), (
        "docs/keys.md is out of date with granjax/schemas/scene.json: regenerate it with "
        "`python -m granjax.scene._keys --write`")


def test_every_key_of_the_schema_has_a_description():
    s = schema("scene")
    tables = set(s["properties"]["data"]["properties"])  # $refs: their columns come from the table schemas
    missing = [".".join(p) for root in (s, s["$defs"]["table"]) for p, node in _nodes(root)
               if "description" not in node and not (p[:1] == ("data",) and len(p) == 2 and p[1] in tables)]
    assert not missing, f"add a description to these keys of granjax/schemas/scene.json: {missing}"


def test_schema_is_valid_and_its_defaults_and_examples_fit_it():
    s = schema("scene")
    jsonschema.Draft202012Validator.check_schema(s)
    for root in (s, s["$defs"]["table"]):
        for path, node in _nodes(root):
            values = list(node.get("examples", [])) + ([node["default"]] if "default" in node else [])
            for value in values:
                v = jsonschema.Draft202012Validator({**node, "$defs": s["$defs"]})
                assert v.is_valid(value), (path, value)


def test_reference_names_every_key_and_section():
    text = reference()
    s = schema("scene")
    for root in (s, s["$defs"]["table"]):
        for path, _ in _nodes(root):
            if not path[-1].startswith("<"):
                assert re.search(rf"[`.\[]{re.escape(path[-1])}[`.\]]", text), path
    for sec in sections():
        assert ("## Top level" if not sec.path else f"## `{sec.label}`") in text
    for heading in ("## `[units]`", "## `[options]`", "## `[data.<table>]`", "## `[parameters.<name>]`"):
        assert heading in text
    # one line per key, with its values, range and default
    assert '- `fidelity`: `"one_sided"` | `"symmetric"` | `"coupled"` | `"auto"`; default `"auto"`.' in text
    assert "- `solid_fraction`: number in (0, 1]; default `0.6`." in text
    assert "- `y.column` (required): string." in text


def test_keys_of_one_scene_kind_say_so():
    props = schema("scene")["properties"]
    for kind, keys in kind_keys().items():
        for k in keys:
            assert props[k]["description"].lower().startswith(kind), k
    for kind, keys in kind_options().items():
        for k in keys:
            assert props["options"]["properties"][k]["description"].lower().startswith(kind), k


def test_granjax_keys_prints_the_reference(capsys):
    assert main(["keys"]) == 0
    assert capsys.readouterr().out == reference()


def test_help_names_keys_and_init(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "granjax keys" in out and "docs/keys.md" in out and "granjax init couette|incline TABLE" in out


def test_help_lists_every_table_key_of_the_schema(capsys):
    """--help's table options are generated from the schema: every key of [data.<table>], every
    value of an enum key (issue 40: it said format (csv|parquet) and had neither velocity nor slip)."""
    with pytest.raises(SystemExit):
        main(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    line = out[out.index("Table options"):out.index("The tables present decide")]
    for key, node in schema("scene")["$defs"]["table"]["properties"].items():
        assert f" {key} (" in line, key
        if "enum" in node:
            assert f"{key} ({'|'.join(node['enum'])}" in line, key
    assert "format (csv|csv;|tsv|parquet" in line and "velocity (mean|surface" in line and " slip (" in line


def test_regenerating_script_checks_the_doc():
    from granjax.scene._keys import main as keys_main

    assert keys_main(["--check"]) == 0


# --------------------------------------------------------------------------------------------
# misplaced keys


def _problem(scene: dict) -> str:
    with pytest.raises(DataError) as e:
        load_scene({"scene": "couette", "data": {"velocity": {"path": "v.csv"}}, **scene})
    return str(e.value)


@pytest.mark.parametrize("scene, expected", [
    ({"bead_diameter": 2.0}, "key 'bead_diameter' belongs in [units], not at the top level: write "
                             "`bead_diameter = 2.0` below the `[units]` line"),
    ({"loss": "huber"}, "key 'loss' belongs in [options], not at the top level: write `loss = \"huber\"` "
                        "below the `[options]` line"),
    ({"options": {"fidelity": "auto"}}, "key 'options.fidelity' belongs at the top level, not in [options]: "
                                        "write `fidelity = \"auto\"` above the first [section] line"),
    ({"velocity": "mm/s"}, "key 'velocity' belongs in [units], not at the top level"),  # a unit, not a table
    ({"units": {"wall_at": 40}}, "key 'units.wall_at' belongs in [options] or in [data.<table>.y], not in "
                                 "[units]: write `wall_at = 40` below the `[options]` line; or `y.wall_at = 40` "
                                 "below the `[data.<table>]` line"),
    ({"data": {"velocity": {"path": "v.csv", "wall_at": 3}}},
     "key 'data.velocity.wall_at' belongs in [options] or in [data.velocity.y], not in [data.velocity]"),
    ({"options": {"path": "v.csv"}}, "key 'options.path' belongs in [data.<table>], not in [options]: write "
                                     "`path = \"v.csv\"` below the `[data.<table>]` line"),
])
def test_a_misplaced_key_names_its_section(scene, expected):
    text = " ".join(_problem(scene).split())
    assert expected in text
    assert "did you mean" not in text and "unknown key" not in text


def test_a_table_at_the_top_level_belongs_in_data():
    text = _problem({"density": {"path": "d.csv"}})
    assert "key 'density' belongs in [data], not at the top level: write `density = { path = \"d.csv\" }` " \
           "below the `[data]` line" in text


def test_an_unknown_key_keeps_its_did_you_mean():
    text = _problem({"fidelty": "auto", "bead_diameter": 1.0})
    assert "unknown key(s) 'fidelty' (did you mean 'fidelity'?)" in text
    assert "key 'bead_diameter' belongs in [units]" in text and "2 problems" in text


def test_cli_misplaced_key_exit_2_names_file_and_key(tmp_path, capsys):
    scene = tmp_path / "scene.toml"
    scene.write_text('scene = "couette"\nbead_diameter = 2.0\n[data.velocity]\npath = "v.csv"\n')
    assert main(["validate", str(scene)]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert err.startswith("granjax: error: Invalid input in scene") and "scene.toml" in err
    assert "key 'bead_diameter' belongs in [units]" in err and "Traceback" not in err


# --------------------------------------------------------------------------------------------
# granjax init


def _couette_rows(n=8):
    return [(i, math.exp(-i / 2.0), 0.01 + 0.02 * math.exp(-i / 2.0)) for i in range(n)]


def test_init_couette_from_a_european_csv_with_a_bom(tmp_path, capsys):
    table = tmp_path / "piv.csv"
    body = "".join(f"{i};{v:.6f};{e:.6f};21\n".replace(".", ",") for i, v, e in _couette_rows())
    table.write_bytes(("\ufeffdepth;u (mm/s);u_err;T\n" + body).encode("utf-8"))
    out = tmp_path / "piv.toml"
    assert main(["init", "couette", str(table), "--out", str(out)]) == 0
    text = out.read_text()
    assert 'columns = { y = "depth", v = "u (mm/s)", v_err = "u_err" }' in text
    assert 'format = "csv;"' in text and 'path = "piv.csv"' in text
    assert "#   T: not used (not recognised" in text
    assert '# The column names suggest velocity = "mm/s" (written below' in text
    assert '\nvelocity = "mm/s"\n' in text  # the unit the header names, written
    # every optional key of a Couette scene is there, commented out; no incline-only key
    for key in ("title", "fidelity", "lam_link", "length", "bead_diameter", "wall_at",
                "n_layers", "max_steps", "loss", "scale_errors", "shared_lambda_bootstrap", "constants",
                "keep", "y", "error_model"):
        assert f"\n# {key} = " in text, key
    for key in ("xi_family", "froude", "base_slip", "solid_fraction", "g", "slip", "velocity"):
        assert f"# {key} = " not in text, key
    assert "theta_deg" not in text  # no incline column in an example (constants)
    assert "these tables bring: log_v0, lam, lam_star" in text
    capsys.readouterr()
    assert main(["validate", str(out)]) == 0, capsys.readouterr().err
    assert "valid couette scene; tables: velocity (8 rows)" in capsys.readouterr().out


def test_init_prints_the_template_with_paths_from_the_current_folder(tmp_path, monkeypatch, capsys):
    (tmp_path / "data").mkdir()
    table = tmp_path / "data" / "shear.csv"
    table.write_text("n,v,rho\n" + "".join(f"{i},{v:.6f},{0.6 - 0.2 * v + 0.001 * (-1) ** i:.6f}\n"
                                             for i, v, _ in _couette_rows(10)))
    monkeypatch.chdir(tmp_path)
    assert main(["init", "couette", "data/shear.csv"]) == 0
    text = capsys.readouterr().out
    assert "[data.velocity]\n" in text and "[data.density]\n" in text and 'path = "data/shear.csv"' in text
    assert "\ncolumns = " not in text  # the names are the canonical ones
    (tmp_path / "scene.toml").write_text(text)
    assert main(["validate", "scene.toml"]) == 0, capsys.readouterr().err


def test_init_incline_flow_tsv_holds_the_length_fixed(tmp_path, capsys):
    table = tmp_path / "flows.tsv"
    rows = [(22, 5, 0.5), (24, 5, 1.0), (26, 5, 1.6), (28, 5, 2.4), (24, 8, 2.0), (26, 8, 3.2)]
    table.write_text("# runs of the chute\nangle\tthickness\tu_mean\tnotes\n"
                     + "".join(f"{a}\t{h}\t{u}\trun\n" for a, h, u in rows))
    out = tmp_path / "flows.toml"
    assert main(["init", "incline", str(table), "--out", str(out)]) == 0
    text = out.read_text()
    assert 'columns = { theta_deg = "angle", h = "thickness", u = "u_mean" }' in text
    assert "\nformat = " not in text  # .tsv: tabs by the file's ending
    assert "\nL = { value = 1.0, vary = false }" in text
    for key in ("xi_family", "froude", "angle_factor", "flow_rule", "g", "base_slip", "solid_fraction"):
        assert f"\n# {key} = " in text, key
    for key in ("fidelity", "lam_link", "wall_at", "n_layers", "y"):
        assert f"# {key} = " not in text, key
    capsys.readouterr()
    assert main(["validate", str(out)]) == 0, capsys.readouterr().err


def test_init_incline_one_file_two_tables(tmp_path, capsys):
    table = tmp_path / "hysteresis.csv"
    table.write_text("theta_deg,h_stop,h_start\n21,8,9\n23,4,5\n25,2,3\n27,1,1.5\n")
    out = tmp_path / "h.toml"
    assert main(["init", "incline", str(table), "--out", str(out)]) == 0
    text = out.read_text()
    assert "[data.h_stop]" in text and "[data.h_start]" in text and "[data.flow]" not in text
    capsys.readouterr()
    assert main(["validate", str(out)]) == 0, capsys.readouterr().err


def test_init_names_required_columns_it_could_not_find(tmp_path, capsys):
    table = tmp_path / "profile.csv"
    table.write_text("z_mm,vx\n0,0\n1,1\n2,1.5\n3,1.8\n")
    assert main(["init", "incline", str(table)]) == 0
    text = capsys.readouterr().out
    assert "[data.profile]" in text and 'columns = { z = "z_mm", v = "vx" }' in text
    assert "# REQUIRED: no column of profile.csv was recognised as theta_deg" in text
    assert "constants = { h = <value> }" in text


def test_init_never_overwrites(tmp_path, capsys):
    table = tmp_path / "v.csv"
    table.write_text("n,v\n0,1\n1,0.5\n2,0.2\n")
    out = tmp_path / "scene.toml"
    out.write_text("mine\n")
    assert main(["init", "couette", str(table), "--out", str(out)]) == 2
    err = " ".join(capsys.readouterr().err.split())  # (wrapped where the path's length puts it)
    assert "exists" in err and "never overwrites" in err and out.read_text() == "mine\n"


@pytest.mark.parametrize("argv, needle", [
    (["init", "couette", "missing.csv"], "missing.csv: table does not exist"),
    (["init", "couette", "empty.csv"], "empty.csv: table is empty (no header line)"),
    (["init", "couette", "comments.csv"], "comments.csv: table is empty (no header line)"),
    (["init", "shear", "ab.csv"], "unknown scene kind 'shear'; the kinds are couette and incline"),
    (["init", "couette", "ab.csv"], "no column of its header (a, b) says which couette table it is"),
    (["init", "incline", "dup.csv"], "column name 'a' appears twice in the header"),
    (["init", "couette", "."], "table is a directory"),
])
def test_init_bad_input_is_one_error_exit_2(argv, needle, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "empty.csv").write_text("")
    (tmp_path / "comments.csv").write_text("# a comment\n\n")
    (tmp_path / "ab.csv").write_text("a,b\n1,2\n")
    (tmp_path / "dup.csv").write_text("a,a\n1,2\n")
    assert main(argv) == 2
    cap = capsys.readouterr()
    err = " ".join(cap.err.split())
    assert err.startswith("granjax: error: ") and needle in err and "Traceback" not in err
    assert cap.out == "" and "\n\n" not in cap.err.strip()


@pytest.mark.parametrize("kind, names, mapped, unknown", [
    ("couette", ["Depth (mm)", "U_mm_s", "sigma_u", "phi", "run"],
     {"y": "Depth (mm)", "v": "U_mm_s", "v_err": "sigma_u", "rho": "phi", "profile_id": "run"}, []),
    ("couette", ["n", "y", "v", "dv", "velocity"], {"n": "n", "y": "y", "v": "v", "v_err": "dv"}, ["velocity"]),
    ("incline", ["theta", "h_mm", "u", "u_std", "z", "velocity", "T"],
     {"theta_deg": "theta", "h": "h_mm", "u": "u", "u_err": "u_std", "z": "z", "v": "velocity"}, ["T"]),
    ("incline", ["theta_rad", "hstop"], {"h_stop": "hstop"}, ["theta_rad"]),  # radians are not degrees
])
def test_map_columns(kind, names, mapped, unknown):
    assert map_columns(kind, names) == (mapped, unknown)


def test_read_header_delimiters(tmp_path):
    for text, fmt in (("a,b;c\n", "csv"), ("a;b;c,d\n", "csv;"), ("a\tb\tc\n", "tsv"), ("\ufeff#x\n a , b \n", "csv")):
        p = tmp_path / "t.csv"
        p.write_bytes(text.encode("utf-8"))
        names, got = read_header(p)
        assert got == fmt and names[0] == "a", (text, names, got)


@pytest.mark.parametrize("argv", [["keys"], ["init", "couette", "TABLE"]])
def test_keys_and_init_import_no_heavy_module(argv, tmp_path):
    table = tmp_path / "v.csv"
    table.write_text("n,v\n0,1\n")
    argv = [str(table) if a == "TABLE" else a for a in argv]
    code = ("import sys\nfrom granjax.cli import main\nmain(sys.argv[1:])\n"
            "bad = [m for m in ('jax', 'jaxlib', 'matplotlib', 'pandas', 'scipy') if m in sys.modules]\n"
            "sys.stderr.write('HEAVY=' + ','.join(bad) + '\\n')\n")
    r = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True)
    assert "HEAVY=\n" in r.stderr, r.stderr


# --------------------------------------------------------------------------------------------
# issue 40: parameters and units out of place, init for surface velocities, per-run columns


@pytest.mark.parametrize("scene, expected", [
    ({"data": {"velocity": {"path": "v.csv", "lam": 3.0}}},
     "key 'data.velocity.lam' belongs in [parameters], not in [data.velocity]: write `lam = 3.0` below the "
     "`[parameters]` line"),
    ({"lam_star": {"value": 1.0, "min": 0.1}},
     "key 'lam_star' belongs in [parameters], not at the top level: write `lam_star = { value = 1.0, min = 0.1 }`"),
    ({"options": {"xi[26]": 2.0}}, "key 'options.xi[26]' belongs in [parameters], not in [options]"),
    ({"parameters": {"lam_star": {"value": 1.0, "bead_diameter": 2.0}}},
     "key 'parameters.lam_star.bead_diameter' belongs in [units], not in [parameters.lam_star]: write "
     "`bead_diameter = 2.0` below the `[units]` line"),
])
def test_a_parameter_or_unit_out_of_place_names_its_section(scene, expected):
    text = " ".join(_problem(scene).split())
    assert expected in text, text
    assert "unknown key" not in text and "a parameter is a number or a table" not in text


def test_a_bad_parameter_beside_a_misplaced_key_is_still_named():
    text = " ".join(_problem({"parameters": {"lam": {"value": "x", "bead_diameter": 2.0}}}).split())
    assert "key 'parameters.lam.bead_diameter' belongs in [units]" in text
    assert "key parameters.lam: a parameter is a number or a table" in text


def _flow_rows(n=8):
    return [(f"C{i:03d}", 22 + 2 * (i % 4), 4.0 + i, 0.05 * (1 + i), 0.002) for i in range(n)]


@pytest.mark.parametrize("u, velocity", [("u_surf", "surface"), ("u_m_s", None), ("u_surface (m/s)", "surface")])
def test_init_incline_flow_of_surface_velocities_and_no_profile_id(u, velocity, tmp_path, capsys):
    table = tmp_path / "flows.csv"
    err = u.replace(" (m/s)", "") + "_err"
    table.write_text(f"run_id,theta_deg,h_mm,{u},{err}\n" + "".join(f"{r},{a},{h},{v},{e}\n"
                                                               for r, a, h, v, e in _flow_rows()))
    out = tmp_path / "flows.toml"
    assert main(["init", "incline", str(table), "--out", str(out)]) == 0
    text = out.read_text()
    assert f'columns = {{ h = "h_mm", u = "{u}", u_err = "{err}" }}' in text  # no profile_id = "run_id"
    assert "#   run_id: not used (read as profile_id, which the tables below do not take)" in text
    assert ('\nvelocity = "surface"\n' in text) == (velocity == "surface")
    assert '\nlength = "mm"\n' in text
    capsys.readouterr()
    assert main(["validate", str(out)]) == 0, capsys.readouterr().err
    assert "tables: flow (8 rows)\n" in capsys.readouterr().out  # one profile per row no more


def test_init_couette_in_mm_writes_the_unit_and_asks_for_the_bead_diameter(tmp_path, capsys):
    table = tmp_path / "campaign.csv"
    rows = [(f"R{r}", 2.0 * i, 10.0 * r * math.exp(-i / 2.0), 0.05, 5 * r, 100 + r)
            for r in (1, 2, 3) for i in range(8)]
    table.write_text("run,depth_mm,u_mm_s,u_err,wall_speed_mm_s,frame\n"
                     + "".join(",".join(map(str, row)) + "\n" for row in rows))
    out = tmp_path / "campaign.toml"
    assert main(["init", "couette", str(table), "--out", str(out)]) == 0
    text = out.read_text()
    assert '\nlength = "mm"\n' in text and '\nvelocity = "mm/s"\n' in text
    assert "# REQUIRED: the positions y are in mm: give the bead diameter in mm" in " ".join(text.split("\n#  "))
    for key in ("slip", "velocity = \"mean\"", "theta_deg", "h = 10.0"):  # incline keys and columns
        assert key not in text, key
    assert "\n# [plot]\n" in text and '\n# x = "wall_speed_mm_s"\n' in text
    assert "not used above: wall_speed_mm_s, frame." in " ".join(text.replace("#   ", "").split())
    capsys.readouterr()
    assert main(["validate", str(out)]) == 2  # length = mm without the bead diameter: refused
    err = " ".join(capsys.readouterr().err.split())
    assert "distances y are in 'mm': give units.bead_diameter" in err and "campaign.csv" in err
    filled = (text.replace("# bead_diameter = <the bead diameter>", "bead_diameter = 2.0")
              .replace("# [plot]", "[plot]").replace('# x = "wall_speed_mm_s"', 'x = "wall_speed_mm_s"'))
    out.write_text(filled)
    assert main(["validate", str(out)]) == 0, capsys.readouterr().err
    assert "tables: velocity (24 rows, 3 profiles)" in capsys.readouterr().out
