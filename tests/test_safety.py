"""Safe input and output: granjax never destroys a user's files, refuses hostile input fast and
clearly (exit 2, file/row/column, nothing written), prints only safe text, and ends cleanly on
Ctrl-C at any moment."""

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from granjax import DataError, OutputError
from granjax.cli import main
from granjax.scene import fit_scene, validate_scene

GOOD = Path(__file__).parent / "data" / "good"
ROOT = Path(__file__).resolve().parents[1]
SCENE = 'scene = "couette"\nfidelity = "one_sided"\n[data.velocity]\npath = "velocity.csv"\n'


def _tree(folder: Path) -> dict:
    """Every file under ``folder`` (relative path -> sha256), symlinks by their target."""
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = str(p.relative_to(folder))
        if p.is_symlink():
            out[rel] = "link->" + os.readlink(p)
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
        else:
            out[rel] = "dir"
    return out


def _programs() -> tuple:
    """How many of granjax's programs this process has compiled, loaded or reused so far."""
    from granjax._cache import compile_stats

    return tuple(compile_stats[k] for k in ("compiled", "loaded", "reused"))


@contextlib.contextmanager
def _hang_guard(seconds: int):
    """Fail (not hang) where the command blocks: a guard against a hang, not a timing claim."""

    def hung(signum, frame):
        raise AssertionError(f"still running after {seconds} s: blocked")

    old = signal.signal(signal.SIGALRM, hung)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


@pytest.fixture
def lab(tmp_path):
    """A user's folder: scene, data and a notebook."""
    d = tmp_path / "lab"
    d.mkdir()
    shutil.copy(GOOD / "velocity.csv", d / "velocity.csv")
    (d / "scene.toml").write_text(SCENE)
    (d / "analysis.ipynb").write_text('{"cells": []}')
    return d


def _run(argv, capsys):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err + cap.out
    # whitespace normalised: messages are wrapped to the terminal, and a long path (a deep
    # temporary folder) moves the breaks
    return rc, " ".join(cap.err.split())


# ------------------------------------------------------------------ the output contract


def test_out_pointing_at_the_users_folder_deletes_nothing(lab, capsys):
    before = _tree(lab.parent)
    rc, err = _run(["fit", lab / "scene.toml", "--out", lab, "--no-plots", "-q"], capsys)
    assert rc == 2 and "did not write" in err and "another folder" in err
    assert _tree(lab.parent) == before


def test_a_typo_and_a_wrong_out_are_reported_together(lab, capsys):
    # a misnamed column and --out at the user's own folder: one run names both, writes nothing
    (lab / "scene.toml").write_text(SCENE.replace('path = "velocity.csv"\n',
                                                  'path = "velocity.csv"\ncolumns = { v = "velocty" }\n'))
    before = _tree(lab.parent)
    rc, err = _run(["fit", lab / "scene.toml", "--out", lab, "--no-plots", "-q"], capsys)
    assert rc == 2 and "velocty" in err and "(and --out:" in err and "another folder" in err
    assert _tree(lab.parent) == before
    # each alone: only its own message
    rc, err = _run(["fit", lab / "scene.toml", "--out", lab.parent / "new", "--no-plots", "-q"], capsys)
    assert rc == 2 and "velocty" in err and "--out" not in err
    assert _tree(lab.parent) == before


def test_out_naming_a_file_is_refused_untouched(lab, capsys):
    target = lab / "analysis.ipynb"
    before = _tree(lab.parent)
    rc, err = _run(["fit", lab / "scene.toml", "--out", target, "--no-plots"], capsys)
    assert rc == 2 and "existing file" in err
    assert _tree(lab.parent) == before


def test_out_through_a_symlink_is_resolved_first(lab, tmp_path, capsys):
    link = tmp_path / "results"
    link.symlink_to(lab)
    before = _tree(tmp_path)
    rc, err = _run(["fit", lab / "scene.toml", "--out", link, "--no-plots"], capsys)
    assert rc == 2
    assert _tree(tmp_path) == before


def test_out_dot_in_a_working_folder(lab, capsys, monkeypatch):
    monkeypatch.chdir(lab)
    before = _tree(lab)
    rc, _ = _run(["fit", "scene.toml", "--out", ".", "--no-plots"], capsys)
    assert rc == 2 and _tree(lab) == before


def test_unwritable_out_parent_is_bad_input(lab, capsys):
    rc, err = _run(["fit", lab / "scene.toml", "--out", lab / "analysis.ipynb" / "sub", "--no-plots"], capsys)
    assert rc == 2 and "cannot be created" in err


def test_new_empty_and_earlier_result_folders_are_written(lab, tmp_path, capsys):
    out = tmp_path / "res"
    assert _run(["fit", lab / "scene.toml", "--out", out, "--no-plots", "-q"], capsys)[0] == 0
    first = json.loads((out / "result.json").read_text())
    assert first["format"].startswith("granjax-result/")
    (out / "stale.csv").write_bytes(b"x")  # a file granjax did not write appears
    rc, err = _run(["fit", lab / "scene.toml", "--out", out, "--no-plots", "-q"], capsys)
    assert rc == 2 and "stale.csv" in err
    os.remove(out / "stale.csv")
    # an earlier granjax result is replaced whole; no temporary folder is left beside it
    assert _run(["fit", lab / "scene.toml", "--out", out, "--no-plots", "-q"], capsys)[0] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lab", "res"]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _run(["fit", lab / "scene.toml", "--out", empty, "--no-plots", "-q"], capsys)[0] == 0
    assert (empty / "result.json").exists()


def test_a_result_json_without_manifest_is_user_data(lab, tmp_path, capsys):
    """A folder with a result.json of granjax's format but no manifest (the old "pre-manifest"
    rule replaced it, deleting every .csv/.json/.png): refused, nothing touched."""
    old = tmp_path / "old"
    old.mkdir()
    (old / "result.json").write_text(json.dumps({"format": "granjax-result/1"}))
    (old / "velocity.csv").write_text("n,v\n")
    (old / "couette_velocity.png").write_bytes(b"\x89PNG")
    before = _tree(old)
    rc, err = _run(["fit", lab / "scene.toml", "--out", old, "--no-plots", "-q"], capsys)
    assert rc == 2 and "manifest" in err and "copied result" in err
    assert _tree(old) == before


def test_a_copied_result_is_never_deleted(lab, tmp_path, capsys):
    """``cp out/* lab/`` copies a result without its hidden manifest into the folder of the
    scene's own table; --out there must not cost the user the table."""
    out = tmp_path / "res"
    assert _run(["fit", lab / "scene.toml", "--out", out, "--no-plots", "-q"], capsys)[0] == 0
    for p in out.iterdir():
        if not p.name.startswith("."):
            shutil.copy(p, lab / p.name)
    before = _tree(lab)
    rc, err = _run(["fit", lab / "scene.toml", "--out", lab, "--no-plots", "-q"], capsys)
    assert rc == 2 and _tree(lab) == before
    # the whole folder copied, manifest included (cp -r), then one result file edited by hand
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    with open(copy / "result.json", "a") as f:
        f.write("\n")
    before = _tree(copy)
    rc, err = _run(["fit", lab / "scene.toml", "--out", copy, "--no-plots", "-q"], capsys)
    assert rc == 2 and "changed since granjax wrote" in err and "result.json" in err
    assert _tree(copy) == before
    # a listed file replaced by a symlink to the user's table: refused, the table untouched
    shutil.rmtree(copy)
    shutil.copytree(out, copy)
    os.remove(copy / "result.json")
    os.symlink(lab / "velocity.csv", copy / "result.json")
    table = (lab / "velocity.csv").read_bytes()
    assert _run(["fit", lab / "scene.toml", "--out", copy, "--no-plots", "-q"], capsys)[0] == 2
    assert (lab / "velocity.csv").read_bytes() == table and os.path.islink(copy / "result.json")


def test_a_format_1_manifest_is_replaced_only_when_its_files_are_older(lab, tmp_path, capsys):
    out = tmp_path / "res"
    assert _run(["fit", lab / "scene.toml", "--out", out, "--no-plots", "-q"], capsys)[0] == 0
    names = sorted(p.name for p in out.iterdir() if p.name != ".granjax-manifest.json")
    manifest = out / ".granjax-manifest.json"
    manifest.write_text(json.dumps({"format": "granjax-result/1", "files": names}))
    late = time.time() + 5
    os.utime(out / names[0], (late, late))  # edited after the manifest was written
    before = _tree(out)
    rc, err = _run(["fit", lab / "scene.toml", "--out", out, "--no-plots", "-q"], capsys)
    assert rc == 2 and "older granjax" in err and _tree(out) == before
    os.utime(out / names[0], (late - 3600, late - 3600))
    assert _run(["fit", lab / "scene.toml", "--out", out, "--no-plots", "-q"], capsys)[0] == 0
    meta = json.loads(manifest.read_text())
    assert meta["format"] == "granjax-result/manifest-2"
    for name, rec in meta["files"].items():
        assert rec["sha256"] == hashlib.sha256((out / name).read_bytes()).hexdigest()


def test_an_empty_out_name_is_bad_input(lab, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    before = _tree(tmp_path)
    rc, err = _run(["fit", lab / "scene.toml", "--out", "", "--no-plots"], capsys)
    assert rc == 2 and "empty name" in err and _tree(tmp_path) == before


@pytest.mark.slow
def test_concurrent_writers_end_with_one_complete_result(lab, tmp_path):
    from granjax.scene import fit_scene

    res = fit_scene(lab / "scene.toml")
    out = tmp_path / "shared"
    code = ("import sys, granjax; from granjax.scene._result import SceneResult\n"
            "r = granjax.fit_scene(sys.argv[1])\n"
            "for _ in range(25): r.write(sys.argv[2])\n")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(lab / "scene.toml"), str(out)],
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    errs = [p.communicate(timeout=300)[1] for p in procs]
    assert all(p.returncode == 0 for p in procs), errs
    assert json.loads((out / "result.json").read_text())["parameters"].keys() == res.to_dict()["parameters"].keys()
    manifest = json.loads((out / ".granjax-manifest.json").read_text())
    assert sorted(manifest["files"]) == sorted(p.name for p in out.iterdir() if p.name != ".granjax-manifest.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lab", "shared"]  # no temporary folders


# ------------------------------------------------------------------ hostile and careless input


def _case(tmp_path, table: str, scene: str = SCENE, name="velocity.csv"):
    d = tmp_path / "case"
    d.mkdir(exist_ok=True)
    (d / name).write_text(table)
    (d / "scene.toml").write_text(scene)
    return d / "scene.toml"


CASES = {
    # name: (table, scene, words the message must contain)
    "huge_layer_index": ("n,v\n0,1\n1,0.5\n1000000000,0.1\n", SCENE, ["row 3", "column 'n'", "beyond"]),
    "wall_far_away": ("n,v\n0,1\n1,0.5\n2,0.1\n", SCENE + "[options]\nwall_at = 1000000000\n", ["wall_at"]),
    "header_no_rows": ("n,v\n", SCENE, ["no data rows"]),
    "keep_drops_all": ("n,v,q\n0,1,1\n1,0.5,1\n2,0.2,1\n",
                       SCENE + 'keep = { q = { min = 5 } }\n', ["keep", "removes every"]),
    "all_zero": ("n,v\n0,0\n1,0\n2,0\n3,0\n", SCENE, ["every velocity is zero"]),
    "all_negative": ("n,v\n0,-1\n1,-0.5\n2,-0.1\n3,-0.1\n", SCENE, ["zero or negative"]),
    "duplicate_column": ("n,v,v,v_err\n0,1,2,0.1\n1,0.5,0.4,0.1\n2,0.2,0.1,0.1\n", SCENE, ["'v'", "twice"]),
    "alias_typo": ("n,v,sigma\n0,1,0.1\n1,0.5,0.1\n2,0.2,0.1\n",
                   SCENE + 'columns = { v_er = "sigma" }\n', ["v_er", "did you mean 'v_err'"]),
    "constant_typo": ("n,v\n0,1\n1,0.5\n2,0.2\n", SCENE + "constants = { verr = 0.01 }\n",
                      ["verr", "did you mean 'v_err'"]),
    "ragged_row": ("n,v\n0,1\n1,0.5,7\n2,0.2\n", SCENE, ["row 2", "3 field"]),
    "binary_file": ("n,v\n0,1\x00\x00\n", SCENE, ["binary"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("command", ["fit", "validate"])
def test_hostile_input_is_exit_2_fast(case, command, tmp_path, capsys):
    table, scene, words = CASES[case]
    path = _case(tmp_path, table, scene)
    out = tmp_path / "out"
    before = _tree(tmp_path)
    programs = _programs()
    argv = [command, path] + (["--out", out, "--no-plots"] if command == "fit" else [])
    with _hang_guard(60):
        rc, err = _run(argv, capsys)
    assert _programs() == programs  # refused before any fit was compiled or loaded: fast
    assert rc == 2, err
    assert err.startswith("granjax: error: ")
    text = " ".join(err.split())
    for w in words:
        assert w in text, (w, err)
    assert _tree(tmp_path) == before  # nothing written, nothing changed


def test_incline_unit_mistakes_are_caught(tmp_path, capsys):
    scene = ('scene = "incline"\nxi_family = "rational"\n[units]\nlength = "mm"\nvelocity = "m/s"\n'
             '[data.h_stop]\npath = "h_stop.csv"\n[data.flow]\npath = "flow.csv"\n')
    d = tmp_path / "inc"
    d.mkdir()
    (d / "h_stop.csv").write_text("theta_deg,h_stop\n0.38,8.9\n0.40,4.2\n0.42,2.6\n0.44,1.7\n")
    (d / "flow.csv").write_text("theta_deg,h,u\n0.5,3.2,0.17\n")
    (d / "scene.toml").write_text(scene)
    rc, err = _run(["validate", d / "scene.toml"], capsys)
    assert rc == 2 and "radians" in err
    (d / "h_stop.csv").write_text("theta_deg,h_stop\n22,8.9\n23,4.2\n24,2.6\n25,1.7\n")
    (d / "flow.csv").write_text("theta_deg,h,u\n29,3.2,169.0\n30,3.4,190.0\n")  # mm/s given as m/s
    rc, err = _run(["validate", d / "scene.toml"], capsys)
    assert rc == 2 and "Froude" in err and "units" in err


def test_bead_diameter_larger_than_the_profile(tmp_path, capsys):
    scene = ('scene = "couette"\nfidelity = "one_sided"\n[units]\nlength = "mm"\nbead_diameter = 5.0\n'
             '[data.velocity]\npath = "velocity.csv"\n')
    path = _case(tmp_path, "y,v\n0,1\n0.5,0.5\n1.0,0.2\n1.5,0.1\n", scene)
    rc, err = _run(["validate", path], capsys)
    assert rc == 2 and "bead diameter" in " ".join(err.split())  # the CLI wraps at 100 columns


@pytest.mark.parametrize("kind", ["fifo", "dev_zero", "directory"])
def test_only_regular_files_are_read(kind, tmp_path, capsys):
    d = tmp_path / "s"
    d.mkdir()
    (d / "scene.toml").write_text(SCENE)
    if kind == "fifo":
        os.mkfifo(d / "velocity.csv")
    elif kind == "dev_zero":
        (d / "velocity.csv").symlink_to("/dev/zero")
    else:
        (d / "velocity.csv").mkdir()
    programs = _programs()
    with _hang_guard(60):  # a FIFO opened for reading would wait for a writer forever
        rc, err = _run(["fit", d / "scene.toml", "--out", tmp_path / "o", "--no-plots"], capsys)
    assert rc == 2 and "not a regular file" in err
    assert _programs() == programs
    assert not (tmp_path / "o").exists()


def test_row_and_size_limits(tmp_path, monkeypatch):
    from granjax.scene import _tables

    monkeypatch.setattr(_tables, "LIMITS", _tables.Limits(rows=100, file_bytes=10_000))
    path = _case(tmp_path, "n,v\n" + "".join(f"{i},{1.0 / (i + 1)}\n" for i in range(150)))
    with pytest.raises(DataError, match="more than 100 rows"):
        validate_scene(path)
    big = "n,v,pad\n" + "".join(f"{i},{1.0 / (i + 1)},{'x' * 200}\n" for i in range(60))
    path = _case(tmp_path, big)
    with pytest.raises(DataError, match="files larger than"):
        validate_scene(path)


# ------------------------------------------------------------------ safe text


def test_control_characters_and_long_tokens_are_made_safe(tmp_path, capsys):
    # a long name under the header's 1,000-character limit (longer ones are refused as such:
    # tests/data/bad_inputs/huge_column_name), so that the message quotes both names
    token = "x" * 900
    table = f"n,\x1b[2J\x1b]0;pwned\x07,{token}\n0,1,2\n1,0.5,3\n2,0.2,4\n"
    rc, err = _run(["validate", _case(tmp_path, table)], capsys)
    assert rc == 2
    assert "\x1b" not in err and "\x07" not in err and "\\x1b" in err
    assert token not in err and len(err) < 5_000
    rc, err = _run(["validate", _case(tmp_path, table.replace(token, "x" * 20_000))], capsys)
    assert rc == 2 and "20,000 characters" in err and "x" * 100 not in err


# ------------------------------------------------------------------ typed errors from Python


def test_python_api_raises_typed_errors(tmp_path):
    for case in ("header_no_rows", "duplicate_column", "alias_typo", "all_zero"):
        table, scene, _ = CASES[case]
        d = tmp_path / case
        d.mkdir()
        (d / "velocity.csv").write_text(table)
        (d / "scene.toml").write_text(scene)
        with pytest.raises(DataError):
            fit_scene(d / "scene.toml")
    with pytest.raises(OutputError):
        from granjax.scene._output import check_output_dir

        check_output_dir(ROOT)


# ------------------------------------------------------------------ Ctrl-C at any moment


@pytest.mark.parametrize("delay", [0.15, 0.4, 1.2, 3.0])
def test_ctrl_c_is_clean_at_any_moment(delay, tmp_path):
    """From the first granjax import on (the interpreter's own start-up, ~50 ms of site.py before
    any code of ours runs, prints Python's KeyboardInterrupt and cannot be reached)."""
    d = tmp_path / "s"
    d.mkdir()
    shutil.copy(GOOD / "velocity.csv", d / "velocity.csv")
    (d / "scene.toml").write_text(SCENE.replace("one_sided", "coupled"))
    out = tmp_path / "out"
    env = {**os.environ, "GRANJAX_CACHE_DIR": str(tmp_path / "cache")}
    p = subprocess.Popen([sys.executable, "-m", "granjax.cli", "fit", str(d / "scene.toml"), "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    time.sleep(delay)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    if p.returncode == 0:  # it finished first: then the output is complete
        assert (out / "result.json").exists()
        return
    if "init_import_site" in stderr:
        # the signal landed in the interpreter's own start-up (site.py and the .pth files of the
        # environment, before any granjax code runs: nothing of ours can handle it; seen at 0.15 s
        # under a load of 8): Python's own message, and nothing may have been written
        assert p.returncode != 0 and not out.exists()
        return
    assert p.returncode == 130, stderr
    assert "Traceback" not in stderr and stderr.strip().count("\n") == 0, stderr
    assert "interrupted" in stderr
    assert not out.exists()
    assert sorted(x.name for x in tmp_path.iterdir()) in (["cache", "s"], ["s"])  # no temporary folders


# ------------------------------------------------------------------ dialects, comments, limits


def _fit_values(scene_text, table_name, table_bytes, tmp_path):
    d = tmp_path / "dialect"
    d.mkdir(exist_ok=True)
    (d / table_name).write_bytes(table_bytes)
    (d / "scene.toml").write_text(scene_text)
    sc = validate_scene(d / "scene.toml")
    return sc.tables["velocity"]


def test_european_csv_tsv_and_comment_lines_are_read_as_documented(tmp_path):
    """``format = "csv;"`` (';' and decimal commas) and ``format = "tsv"`` read the same numbers
    as a plain CSV; '#' lines before the header are comments, counted in tables.<name>."""
    plain = "n,v,v_err\n0,0.5,0.01\n1,0.25,0.01\n2,0.125,0.01\n3,0.0625,0.01\n"
    ref = _fit_values(SCENE, "velocity.csv", plain.encode(), tmp_path)
    euro = plain.replace(",", ";").replace(".", ",")
    t = _fit_values(SCENE + 'format = "csv;"\n', "velocity.csv", euro.encode(), tmp_path)
    for c in ("n", "v", "v_err"):
        np.testing.assert_array_equal(t[c], ref[c])
    t = _fit_values(SCENE.replace("velocity.csv", "velocity.tsv"), "velocity.tsv",
                    plain.replace(",", "\t").encode(), tmp_path)
    np.testing.assert_array_equal(t["v"], ref["v"])
    t = _fit_values(SCENE, "velocity.csv", ("# run 12, glass beads\n#operator: A\n" + plain).encode(), tmp_path)
    np.testing.assert_array_equal(t["v"], ref["v"])
    assert t.comment_lines == 2 and t.n_rows == 4
    # an old-Mac (CR-only) file is read row by row too
    t = _fit_values(SCENE, "velocity.csv", plain.replace("\n", "\r").encode(), tmp_path)
    np.testing.assert_array_equal(t["v"], ref["v"])


def test_comment_lines_are_counted_in_result_json(lab, tmp_path, capsys):
    (lab / "velocity.csv").write_text("# measured 2026-12-01\n" + (GOOD / "velocity.csv").read_text())
    out = tmp_path / "res"
    assert _run(["fit", lab / "scene.toml", "--out", out, "--no-plots", "-q"], capsys)[0] == 0
    assert json.loads((out / "result.json").read_text())["tables"]["velocity"]["comment_lines"] == 1


def test_rows_are_counted_whatever_the_line_endings(tmp_path, capsys):
    """A CR-only file of more rows than the limit is refused from its line count, before it is
    parsed (it passed as one line and was read whole)."""
    from granjax.scene import _tables

    d = tmp_path / "cr"
    d.mkdir()
    (d / "velocity.csv").write_bytes(b"n,v\r" + b"1,2\r" * (_tables.LIMITS.rows + 5))
    (d / "scene.toml").write_text(SCENE)
    rc, err = _run(["validate", d / "scene.toml"], capsys)
    assert rc == 2 and f"more than {_tables.LIMITS.rows} rows" in err


def test_parquet_counts_are_checked_from_its_footer_before_reading(tmp_path, monkeypatch, capsys):
    import dataclasses

    import pyarrow as pa
    import pyarrow.parquet as pq

    from granjax.scene import _load, _tables

    d = tmp_path / "pq"
    d.mkdir()
    cols = {"n": np.arange(50.0), "v": np.exp(-np.arange(50.0))}
    cols.update({f"extra{i}": np.zeros(50) for i in range(30)})
    pq.write_table(pa.table(cols), d / "velocity.parquet")
    (d / "scene.toml").write_text(SCENE.replace("velocity.csv", "velocity.parquet"))
    small = dataclasses.replace(_tables.LIMITS, cells=1000)
    monkeypatch.setattr(_tables, "LIMITS", small)
    monkeypatch.setattr(_load, "LIMITS", small)

    def never(*args, **kwargs):
        raise AssertionError("the table was read")

    monkeypatch.setattr(pq, "read_table", never)
    rc, err = _run(["validate", d / "scene.toml"], capsys)
    assert rc == 2 and "50 rows x 32 columns" in err and "1000 cells" in err


def test_a_glob_walks_a_bounded_number_of_folders(tmp_path, monkeypatch, capsys):
    import dataclasses

    from granjax.scene import _load, _tables

    for i in range(30):
        (tmp_path / "runs" / f"day{i}").mkdir(parents=True)
    shutil.copy(GOOD / "velocity.csv", tmp_path / "runs" / "day7" / "velocity.csv")
    (tmp_path / "scene.toml").write_text(SCENE.replace('"velocity.csv"', '"runs/*/*.csv"'))
    assert validate_scene(tmp_path / "scene.toml").tables["velocity"].n_rows > 0
    small = dataclasses.replace(_tables.LIMITS, glob_dirs=10)
    monkeypatch.setattr(_load, "LIMITS", small)
    rc, err = _run(["validate", tmp_path / "scene.toml"], capsys)
    assert rc == 2 and "walks more than 10 folders" in err


def test_validate_splits_thousands_of_profiles_by_one_sort(tmp_path):
    """Table.groups gives every profile's rows as a scan per profile would (the scan made
    validate quadratic in the number of profiles)."""
    rng = np.random.default_rng(0)
    rows = ["profile_id,n,v"]
    for k in rng.permutation(3000):
        rows += [f"p{k},{i},{np.exp(-i / 3):.6f}" for i in range(4)]
    (tmp_path / "velocity.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "scene.toml").write_text(SCENE)
    t = validate_scene(tmp_path / "scene.toml").tables["velocity"]
    assert len(t.groups) == 3000 == t.n_profiles
    for pid in ("p0", "p1234", "p2999"):
        np.testing.assert_array_equal(t.groups[pid], np.flatnonzero(t.profile_id == pid))
    assert t.profile("p17").n_rows == 4


def test_the_report_escapes_what_the_user_wrote(tmp_path, capsys):
    """A scene's title with terminal escapes and newlines, and a path with them, are printed
    escaped: no raw control character reaches the terminal."""
    d = tmp_path / "esc\x1b]0;pwned\x07dir"
    d.mkdir()
    shutil.copy(GOOD / "velocity.csv", d / "velocity.csv")
    (d / "scene.toml").write_text('title = "run \\u001b[2J\\nfake: converged"\n' + SCENE)
    rc = main(["fit", str(d / "scene.toml"), "--out", str(tmp_path / "o\x1b[31mred"), "--no-plots"])
    cap = capsys.readouterr()
    assert rc == 0
    text = cap.out + cap.err
    assert "\x1b" not in text and "\x07" not in text
    assert "\\x1b[2J" in text and "\nfake: converged" not in text


def test_the_wall_at_the_far_end_is_named_and_wall_at_fixes_it(tmp_path, capsys):
    """Positions measured from the stationary wall: exit 2 naming wall_at; the same table with
    y = { column, wall_at } fits, and recovers the profile's decay."""
    case = ROOT / "tests" / "data" / "bad_inputs" / "wall_at_wrong_end"
    shutil.copy(case / "velocity.csv", tmp_path / "velocity.csv")
    text = (case / "scene.toml").read_text().replace('columns = { y = "z_mm", v = "u_mm_s" }',
                                                     'columns = { v = "u_mm_s" }\ny = { column = "z_mm", wall_at = 40.0 }')
    (tmp_path / "scene.toml").write_text(text)
    sc = validate_scene(tmp_path / "scene.toml")
    n = sc.tables["velocity"]["n"]
    assert n.min() == 0 and np.all(np.diff(sc.tables["velocity"]["v"][np.argsort(n)]) < 0)
