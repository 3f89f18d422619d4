"""granjax fit-many: many scenes over a 2-worker dask LocalCluster give exactly what `granjax fit`
gives for each (run in its own process), a bad scene is recorded and does not stop the others,
the output folder's rules, the run without dask, a remote scheduler, Ctrl-C, SIGTERM and SIGHUP,
and the worker count.

Every process here (fit-many's, its dask workers', `granjax fit`'s) uses the test session's
program cache (tests/conftest.py), as a lab's repeated runs use theirs; fit-many and `granjax fit`
give the same numbers whether a program was loaded or compiled.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import granjax
from granjax import _many

ROOT = Path(__file__).resolve().parent.parent
COUETTE = "fits/guillard2016_shear/scene.toml"
INCLINE = "fits/forterre_pouliquen_2003/scene.toml"


def _env(**extra):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    env.pop("XLA_FLAGS", None)
    env.update(extra)
    return env


def _granjax(*args, code=None, **kw):
    """``granjax ARGS`` in a new process (or ``code`` run with ARGS as sys.argv[1:])."""
    cmd = [sys.executable, "-m", "granjax.cli", *args] if code is None else \
        [sys.executable, "-c", code, *args]
    return subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _done(proc, timeout=300):
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def _rows(out):
    with open(out / "summary.csv", newline="", encoding="utf-8") as f:
        return list(csv.reader(f))


@pytest.fixture(scope="module")
def bad_scene(tmp_path_factory):
    """The Couette scene with its velocity column misnamed in the table."""
    d = tmp_path_factory.mktemp("bad") / "guillard_renamed"
    shutil.copytree(ROOT / "fits" / "guillard2016_shear", d)
    table = d / "profile.csv"
    table.write_text(table.read_text().replace("u_over_U", "u_over_V", 1))
    return str(d / "scene.toml")


@pytest.fixture(scope="module")
def runs(tmp_path_factory, bad_scene):
    """fit-many over a Couette scene, an incline scene and the bad scene (2 workers), and the
    `granjax fit` of each scene in its own process, two processes at a time."""
    tmp = tmp_path_factory.mktemp("fit_many")
    scenes = [COUETTE, INCLINE, bad_scene]
    many = _granjax("fit-many", *scenes, "--out", str(tmp / "many"), "--workers", "2",
                    "--no-plots")
    many_result = _done(many)
    refs = {}
    for pair in (scenes[:2], scenes[2:]):
        procs = {s: _granjax("fit", s, "--out", str(tmp / "ref" / str(scenes.index(s))),
                             "--no-plots", "-q") for s in pair}
        refs.update({s: _done(p) for s, p in procs.items()})
    return {"tmp": tmp, "scenes": scenes, "many": many_result, "refs": refs}


@contextlib.contextmanager
def _killed_at_exit(proc):
    """The run's whole session killed on leaving, if it is still there (a failed test)."""
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


def _spy_cluster(monkeypatch, probe) -> list:
    """fit-many's LocalCluster replaced by one that records ``probe(cluster, client, kwargs)``
    once it is up."""
    import distributed

    seen = []
    real = distributed.LocalCluster

    class Spy(real):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            with distributed.Client(self) as client:
                seen.append(probe(self, client, kwargs))

    monkeypatch.setattr(distributed, "LocalCluster", Spy)
    return seen


@pytest.mark.slow
def test_fit_many_is_granjax_fit_per_scene(runs):
    code, out, err = runs["many"]
    assert code == 2, err  # one scene had bad input, none failed otherwise
    assert "Traceback" not in err and "wrote" in out and "dask is not installed" not in err
    many, tmp = runs["tmp"] / "many", runs["tmp"]
    rows = _rows(many)
    names = _many.folder_names(runs["scenes"])
    assert names[:2] == ["fits__guillard2016_shear", "fits__forterre_pouliquen_2003"]
    header, body = rows[0], {r[0]: dict(zip(rows[0], r)) for r in rows[1:]}
    assert [r[0] for r in rows[1:]] == runs["scenes"]  # as given, in command-line order
    for i, scene in enumerate(runs["scenes"][:2]):
        ref_code, _, ref_err = runs["refs"][scene]
        assert ref_code == 0, ref_err
        ref = json.loads((tmp / "ref" / str(i) / "result.json").read_text())
        got = json.loads((many / names[i] / "result.json").read_text())
        assert got["parameters"] == ref["parameters"]  # values and stderr, bit for bit
        assert got["statistics"] == ref["statistics"]
        assert sorted(p.name for p in (many / names[i]).iterdir()) == \
            sorted(p.name for p in (tmp / "ref" / str(i)).iterdir())
        row = body[scene]
        assert row["status"] == "ok" and row["message"] == ref["statistics"]["message"]
        assert float(row["chi2"]) == ref["statistics"]["chi2"]
        for name, p in ref["parameters"].items():
            assert float(row[name]) == p["value"]
            assert row[f"{name}_err"] == ("" if p["stderr"] is None else repr(p["stderr"]))
    couette = json.loads((many / names[0] / "result.json").read_text())["parameters"]
    incline = json.loads((many / names[1] / "result.json").read_text())["parameters"]
    assert header == list(_many.COLUMNS) + [c for k in [*couette, *incline]
                                            for c in (k, f"{k}_err")]
    assert not set(couette) & set(incline)
    for name in incline:  # the Couette scene has no such parameter: empty
        assert body[runs["scenes"][0]][name] == "" == body[runs["scenes"][0]][f"{name}_err"]


@pytest.mark.slow
def test_bad_scene_is_recorded_as_granjax_fit_reports_it(runs):
    bad = runs["scenes"][2]
    ref_code, ref_out, ref_err = runs["refs"][bad]
    assert ref_code == 2 and ref_err.startswith("granjax: error: ")
    row = {r[0]: r for r in _rows(runs["tmp"] / "many")[1:]}[bad]
    assert row[1] == "bad_input"
    # the same text: `granjax fit` wraps it at 100 columns, the summary keeps it on one line
    assert row[2] == " ".join(ref_err[len("granjax: error: "):].split())
    assert "\n" not in row[2]
    assert "u_over_U" in row[2] and all(cell == "" for cell in row[3:])
    many = runs["tmp"] / "many"
    assert not (many / _many.folder_names(runs["scenes"])[2]).exists()
    marker = json.loads((many / _many.MARKER).read_text())
    assert set(marker["folders"]) == set(_many.folder_names(runs["scenes"]))
    assert not [p for p in many.iterdir() if ".tmp-" in p.name]


@pytest.mark.slow
def test_without_dask_one_process(runs, bad_scene, tmp_path):
    """dask hidden from the import system: the scenes are fitted in this one process, said on
    stderr, with the same results."""
    hide = ("import sys; sys.modules['distributed'] = sys.modules['dask'] = None; "
            "from granjax.cli import main; sys.exit(main(sys.argv[1:]))")
    code, out, err = _done(_granjax("fit-many", COUETTE, bad_scene, "--out", str(tmp_path / "o"),
                                    "--no-plots", code=hide))
    flat = " ".join(err.split())  # wrapped to the terminal
    assert code == 2 and "dask is not installed" in flat and "one after the other" in flat
    assert "Traceback" not in err
    rows = _rows(tmp_path / "o")
    assert [r[:2] for r in rows[1:]] == [[COUETTE, "ok"], [bad_scene, "bad_input"]]
    got = json.loads((tmp_path / "o" / "fits__guillard2016_shear" / "result.json").read_text())
    ref = json.loads((runs["tmp"] / "ref" / "0" / "result.json").read_text())
    assert got["parameters"] == ref["parameters"]


def test_remote_scheduler(bad_scene, tmp_path):
    """--scheduler ADDRESS: the tasks run on that cluster's workers, and fit-many leaves the
    cluster running. (One bad scene: it fails at load, nothing is compiled.)"""
    import distributed
    with distributed.LocalCluster(n_workers=1, processes=False, threads_per_worker=1,
                                  protocol="tcp", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        code, out, err = _done(_granjax("fit-many", bad_scene, "--out", str(tmp_path / "o"),
                                        "--scheduler", cluster.scheduler_address))
        assert code == 2 and "wrote" in out, err
        assert [r[:2] for r in _rows(tmp_path / "o")[1:]] == [[bad_scene, "bad_input"]]
        with distributed.Client(cluster) as client:
            assert len(client.scheduler_info()["workers"]) == 1  # still up


def test_local_cluster_workers_run_without_dask_profiler(bad_scene, tmp_path, monkeypatch):
    """The local cluster's workers have dask's statistical profiler off (it samples every
    thread's stack every 10 ms, for a dashboard fit-many's cluster does not have), and the
    caller's dask config is as it was. (One bad scene: nothing is compiled.)"""
    import dask

    seen = _spy_cluster(monkeypatch, lambda cluster, client, kwargs: client.run(
        lambda: dask.config.get("distributed.worker.profile.enabled")))
    before = dask.config.get("distributed.worker.profile.enabled")
    code = _many.fit_many([bad_scene], tmp_path / "o", workers=1, plots=False, progress=False,
                          say=lambda text: None)
    assert code == 2
    assert [list(s.values()) for s in seen] == [[False]]
    assert dask.config.get("distributed.worker.profile.enabled") == before


def test_ctrl_c_stops_cleanly(tmp_path):
    """SIGINT to the whole process group (a terminal's Ctrl-C) once the local cluster is up:
    exit 130, one line on stderr, no traceback, no summary, no process left."""
    proc = _granjax("fit-many", COUETTE, INCLINE, "--out", str(tmp_path / "o"), "--workers", "2",
                    "--no-plots", "--progress", start_new_session=True)
    seen = []
    reader = threading.Thread(target=lambda: seen.extend(iter(lambda: proc.stderr.read(1), "")))
    reader.start()
    deadline = time.monotonic() + 120
    while "fit-many:" not in "".join(seen) and time.monotonic() < deadline:  # the bar: it's up
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    reader.join(timeout=10)
    err = "".join(seen)
    lines = [line for line in err.replace("\r", "\n").splitlines() if line.strip()]
    assert lines[-1].startswith("granjax: interrupted: ") and "no summary.csv" in lines[-1]
    assert all(line.startswith("fit-many:") for line in lines[:-1]), err
    assert not (tmp_path / "o" / "summary.csv").exists()
    time.sleep(2)
    left = subprocess.run(["pgrep", "-s", str(proc.pid)], capture_output=True, text=True).stdout
    assert left == ""


DEM_SHEAR = "fits/dem_shear_U0.1/scene.toml"


def _alive_in_session(sid):
    """The processes of session ``sid`` that are not zombies (from /proc)."""
    alive = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:  # gone meanwhile
            continue
        if int(fields[3]) == sid and fields[0] != "Z":  # state, ppid, pgrp, session
            alive.append(int(entry))
    return alive


def _session_ends(sid, guard=60):
    """The processes left in session ``sid``, after waiting up to ``guard`` s for them to go (the
    resource tracker exits after its parent; a hang guard, not a timing assertion)."""
    deadline = time.monotonic() + guard
    while _alive_in_session(sid) and time.monotonic() < deadline:
        time.sleep(0.2)
    return _alive_in_session(sid)


def _wait_for(predicate, proc, guard=240):
    deadline = time.monotonic() + guard
    while not predicate():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "hang guard"
        time.sleep(0.05)


def _complete(out):
    """The scene folders in ``out`` (each must hold result.json) and that nothing else is there
    but the marker: no summary.csv, no temporary folder or file."""
    entries = sorted(p.name for p in out.iterdir())
    folders = [e for e in entries if not e.startswith(".")]
    assert [e for e in entries if e.startswith(".")] == [_many.MARKER], entries
    assert _many.SUMMARY not in folders
    for name in folders:
        assert (out / name / "result.json").is_file(), name
    return folders


def _interrupted_line(err, signame):
    """The one line of stderr: granjax's, naming the interruption; returns the finished count."""
    assert "Traceback" not in err and "leaked semaphore" not in err, err
    assert "resource_tracker" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    how = "" if signame == "SIGINT" else f" ({signame})"
    assert len(lines) == 1 and lines[0].startswith(f"granjax: interrupted{how}: "), err
    assert lines[0].endswith(", no summary.csv written"), err
    return int(lines[0].split(": ", 2)[2].split(" of ")[0])


@pytest.mark.parametrize("signame, to_group", [("SIGTERM", False), ("SIGTERM", True),
                                               ("SIGHUP", True), ("SIGINT", True)])
@pytest.mark.slow
def test_stop_signal_stops_cleanly(tmp_path, signame, to_group):
    """SIGTERM (to the process, or to its process group as `kill -TERM -PGID`), SIGHUP (a
    terminal's hang-up: the group) and SIGINT, once the first scene's folder is in: exit 128 +
    the signal, one granjax line that counts the finished scenes, the finished folders complete,
    no summary, no temporary file, no traceback, no leaked-semaphore warning, no process left."""
    sig = getattr(signal, signame)
    out = tmp_path / "o"
    scenes = [INCLINE, COUETTE, DEM_SHEAR]
    names = _many.folder_names(scenes)
    # the run is started with SIGHUP at its default even where this test session ignores it
    # (run under nohup: an ignored SIGHUP is inherited, and granjax keeps it ignored, as
    # test_sighup_ignored_by_nohup_stays_ignored checks)
    before = signal.signal(signal.SIGHUP, signal.SIG_DFL)
    try:
        proc = _granjax("fit-many", *scenes, "--out", str(out), "--workers", "2", "--no-plots",
                        "--no-progress", start_new_session=True)
    finally:
        signal.signal(signal.SIGHUP, before)
    with _killed_at_exit(proc):
        _wait_for(lambda: any((out / n / "result.json").is_file() for n in names), proc)
        (os.killpg if to_group else os.kill)(proc.pid, sig)
        code, stdout, err = _done(proc, timeout=120)
    assert code == 128 + sig, err
    assert stdout == ""
    finished = _interrupted_line(err, signame)
    folders = _complete(out)
    # the signal came after the first folder appeared and before the last scene ended: the
    # line counts exactly the complete folders on disk, at least one and not all
    assert finished == len(folders), (finished, folders)
    # the stop came after the first folder appeared and before the last scene ended
    assert finished >= 1, f"no scene finished before the stop: {folders}"
    assert finished <= len(scenes) - 1, f"all {len(scenes)} scenes finished before the stop: {folders}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]  # nothing next to --out
    assert _session_ends(proc.pid) == []


@pytest.mark.slow
def test_sighup_ignored_by_nohup_stays_ignored(tmp_path):
    """Started with SIGHUP ignored (as by nohup), a hang-up of the group stops neither the run
    nor its workers; a SIGTERM then does (and is what the line and the exit code name)."""
    out = tmp_path / "o"
    scenes = [INCLINE, COUETTE, DEM_SHEAR]
    names = _many.folder_names(scenes)
    proc = _granjax("fit-many", *scenes, "--out", str(out), "--workers", "2", "--no-plots",
                    "--no-progress", start_new_session=True,
                    preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    with _killed_at_exit(proc):
        _wait_for(lambda: any((out / n / "result.json").is_file() for n in names), proc)
        os.killpg(proc.pid, signal.SIGHUP)  # were it handled, it would be the stop (it came first)
        proc.send_signal(signal.SIGTERM)
        code, _, err = _done(proc, timeout=120)
    assert code == 143, err
    finished = _interrupted_line(err, "SIGTERM")
    assert finished == len(_complete(out)), err  # the line counts the complete folders
    # the SIGTERM came after the first folder appeared and before the last scene ended
    assert finished >= 1, f"no scene finished before the SIGTERM: {err}"
    assert finished <= len(scenes) - 1, f"all {len(scenes)} scenes finished before the SIGTERM: {err}"
    assert _session_ends(proc.pid) == []


def test_stop_signal_while_the_cluster_starts_is_not_lost(tmp_path):
    """A SIGTERM that comes while the cluster starts (the marker is written, no scene submitted)
    is held back, not dropped: the run stops once the cluster is up, with exit 143."""
    out = tmp_path / "o"
    proc = _granjax("fit-many", INCLINE, COUETTE, "--out", str(out), "--workers", "2",
                    "--no-plots", "--no-progress", start_new_session=True)
    with _killed_at_exit(proc):
        _wait_for((out / _many.MARKER).is_file, proc)
        proc.send_signal(signal.SIGTERM)
        code, _, err = _done(proc, timeout=120)
    assert code == 143, err
    assert _interrupted_line(err, "SIGTERM") == len(_complete(out))
    assert _session_ends(proc.pid) == []


@pytest.mark.slow
def test_sigterm_without_dask(tmp_path):
    """Without dask (one process) SIGTERM stops as Ctrl-C does: exit 143, the finished folder
    kept and counted, no summary, no temporary folder."""
    hide = ("import sys; sys.modules['distributed'] = sys.modules['dask'] = None; "
            "from granjax.cli import main; sys.exit(main(sys.argv[1:]))")
    out = tmp_path / "o"
    proc = _granjax("fit-many", INCLINE, COUETTE, "--out", str(out), "--no-plots",
                    "--no-progress", code=hide, start_new_session=True)
    with _killed_at_exit(proc):
        _wait_for((out / _many.folder_names([INCLINE])[0] / "result.json").is_file, proc)
        proc.send_signal(signal.SIGTERM)
        code, _, err = _done(proc, timeout=120)
    assert code == 143, err
    note, rest = err.split("\n", 1)
    assert "dask is not installed" in note
    assert _interrupted_line(rest, "SIGTERM") == len(_complete(out)) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]


def test_workers_never_more_than_scenes(bad_scene, tmp_path, monkeypatch):
    """--workers 16 for one scene starts one worker process (and the default, one per core, is
    capped the same way). (One bad scene: nothing is compiled.)"""
    assert _many.worker_count(16, 1) == 1 and _many.worker_count(None, 1) == 1
    assert _many.worker_count(2, 5) == 2 and _many.worker_count(16, 3) == 3
    seen = _spy_cluster(monkeypatch, lambda cluster, client, kwargs: (
        kwargs["n_workers"], len(client.scheduler_info()["workers"]), len(cluster.workers)))
    code = _many.fit_many([bad_scene], tmp_path / "o", workers=16, plots=False, progress=False,
                          say=lambda text: None)
    assert code == 2
    assert seen == [(1, 1, 1)]


# ------------------------------------------------------------------------------ in this process


def test_folder_names():
    scenes = ["fits/a/scene.toml", "fits/a.toml", "./fits//a/scene.toml", "../x y/Scene.TOML",
              "/data/run:1.toml", "summary.csv.toml", "scene.toml", ".hidden.toml"]
    assert _many.folder_names(scenes) == [
        "fits__a", "fits__a-2", "fits__a-3", "up__x_y__Scene", "data__run_1", "summary.csv-2",
        "scene", "hidden-2"]


def test_output_folder_rules(tmp_path, capsys):
    """DIR new, empty or an earlier output: accepted; anything else is exit 2, before any fit,
    and nothing in DIR is touched."""
    from granjax.cli import main

    scene = str(ROOT / COUETTE)
    foreign = tmp_path / "theirs"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    assert main(["fit-many", scene, "--out", str(foreign)]) == 2
    assert "holds no earlier fit-many output" in " ".join(capsys.readouterr().err.split())
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert main(["fit-many", scene, "--out", str(a_file)]) == 2
    assert "is a file" in " ".join(capsys.readouterr().err.split()) and a_file.read_text() == "x"
    earlier = tmp_path / "earlier"
    assert _many.prepare_out(earlier, ["one"]) == {"one"}  # new: created, marker written
    (earlier / "one").mkdir()
    (earlier / "summary.csv").write_text("old")
    (earlier / "theirs").mkdir()
    assert _many.prepare_out(earlier, ["one", "two"]) == {"one", "two"}  # an earlier output
    with pytest.raises(granjax.DataError, match="theirs, which fit-many did not write"):
        _many.prepare_out(earlier, ["theirs"])
    assert main(["fit-many", scene, "--out", str(tmp_path / "x"), "--workers", "0"]) == 2
    assert "--workers must be at least 1" in " ".join(capsys.readouterr().err.split())


def test_statuses_and_exit_codes(monkeypatch, tmp_path):
    """fit_one's classification of what fit_scene raises, and the exit code over the rows."""
    def raising(exc):
        def fit_scene(scene, progress=None):
            raise exc
        return fit_scene

    cases = [(granjax.DataError("table t.csv: no column 'v'\n  (have: u)"), "bad_input",
              "table t.csv: no column 'v' (have: u)"),
             (granjax.ParameterError("lam: min 3 > max 2"), "bad_input", "lam: min 3 > max 2"),
             (granjax.NoSolutionError("no decaying solution"), "fit_failed", "no decaying solution"),
             (KeyError("x"), "internal_error", "internal error (KeyError: 'x'); this is a bug")]
    for exc, status, message in cases:
        monkeypatch.setattr(granjax, "fit_scene", raising(exc))
        row = _many.fit_one("s.toml", str(tmp_path / "f"), plots=False)
        assert row["status"] == status and row["message"].startswith(message)
        assert row["chi2"] is None and row["parameters"] == {}
    assert not (tmp_path / "f").exists()
    ok, bad, failed = ({"status": s} for s in ("ok", "bad_input", "fit_failed"))
    assert _many.exit_code([ok, ok]) == 0
    assert _many.exit_code([ok, bad]) == 2
    assert _many.exit_code([bad, failed, ok]) == 1
    assert _many.exit_code([{"status": "internal_error"}, bad]) == 1


@pytest.mark.slow
def test_fit_that_did_not_converge_is_fit_failed(tmp_path):
    """A scene whose fit stops unconverged is written (as granjax fit writes it) and recorded as
    fit_failed with granjax fit's sentence; the exit code over it is 1."""
    good = Path(__file__).parent / "data" / "good"
    shutil.copy(good / "velocity.csv", tmp_path / "velocity.csv")
    scene = tmp_path / "scene.toml"
    scene.write_text('scene = "couette"\nfidelity = "symmetric"\n[options]\nmax_steps = 1\n'
                     '[data.velocity]\npath = "velocity.csv"\n')
    row = _many.fit_one(str(scene), str(tmp_path / "f"), plots=False)
    assert row["status"] == "fit_failed" and "did not converge" in row["message"]
    assert row["chi2"] is not None and row["parameters"]
    d = json.loads((tmp_path / "f" / "result.json").read_text())
    assert d["statistics"]["status"] == "not_converged"
    assert _many.exit_code([row]) == 1
