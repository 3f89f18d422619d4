"""Start-up: whole processes where users wait, interleaved with the floor and the scipy scripts.

Each round runs every command once, in turn (so that the shared machine's drifting load hits
all alike), and the ratios are taken within the round, then the median over rounds is reported:

* floor: ``python -c "import jax; jax.numpy.zeros(1).block_until_ready()"`` (what any JAX
  command pays);
* ``granjax --help``, ``granjax validate SCENE``;
* ``granjax fit SCENE --no-plots`` of a 40-layer symmetric Couette scene with a warm cache and
  with an empty one (cold: a fresh ``GRANJAX_CACHE_DIR`` every round), against
  ``benchmarks/scipy_fit_script.py`` (the same fit in numpy/scipy, the same 10 starts);
* ``granjax fit`` of one table of 200 profiles (30 layers each, symmetric), warm, against
  ``benchmarks/scipy_loop_script.py`` (a plain scipy loop over the same profiles).

Notebooks: each of ``notebooks/*.ipynb`` run top to bottom in a fresh kernel (``nbclient``, as
"Run all" or ``jupyter nbconvert --execute`` would), with a warm cache (after one unreported
priming run), interleaved over rounds with two floors of its own: an empty notebook (the
kernel's start) and one that runs only the notebooks' common import cell.

Two more commands measure the floor of the 200-profile target: ``granjax validate`` of the
batch scene (reading and checking the table, no JAX) and the import of what ``granjax fit``
loads (``granjax.scene`` and JAX). Peak memory is the largest resident set of the process (GNU
time's ``%M``); compile times are those granjax records for its programs
(``GRANJAX_COMPILE_STATS``).
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
import statistics as st
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ._common import Section, fmt_time

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
N_LAYERS = 40
NOTEBOOK_TARGET_S = 10.0
TARGETS = {"help": ("floor", 0.5), "validate": ("floor", 0.6), "fit_warm": ("floor", 1.5),
           "fit_cold": ("floor", 5.0), "batch_warm": ("scipy_loop", 1.0)}


def _profile(n, lam, lam_star, rng, rel=0.03):
    from granjax import couette

    v = np.exp(np.asarray(couette.profile(np.arange(n), lam=lam, lam_star=lam_star, fidelity="symmetric").log_v))
    err = rel * v + 1e-5
    return v + err * rng.standard_normal(n), err


def write_inputs(folder: Path) -> dict:
    """The 40-layer scene and the 200-profile table (fixed seeds)."""
    rng = np.random.default_rng(5)
    v, err = _profile(N_LAYERS, 10.0, 1.5, rng)
    lines = ["n,v,v_err"] + [f"{i},{float(a)!r},{float(e)!r}" for i, (a, e) in enumerate(zip(v, err))]
    (folder / "velocity.csv").write_text("\n".join(lines) + "\n")
    (folder / "scene.toml").write_text('scene = "couette"\nfidelity = "symmetric"\n'
                                       '[data.velocity]\npath = "velocity.csv"\n')
    rows = ["profile_id,n,v,v_err"]
    for k in range(200):
        lam, lam_star = float(rng.uniform(3, 15)), float(rng.uniform(0.4, 1.2))
        v, err = _profile(30, lam, lam_star, rng)
        rows += [f"p{k:03d},{i},{float(a)!r},{float(e)!r}" for i, (a, e) in enumerate(zip(v, err))]
    (folder / "profiles.csv").write_text("\n".join(rows) + "\n")
    (folder / "batch.toml").write_text('scene = "couette"\nfidelity = "symmetric"\n'
                                       '[data.velocity]\npath = "profiles.csv"\n')
    return {"scene": folder / "scene.toml", "batch": folder / "batch.toml", "csv": folder / "velocity.csv",
            "table": folder / "profiles.csv"}


_TIME = shutil.which("time") or ("/usr/bin/time" if os.path.exists("/usr/bin/time") else None)


def _run(cmd, env) -> tuple[float, float, int, str, float]:
    """(wall seconds, peak RSS of the process in MB, exit code, stderr tail, CPU seconds).

    The peak and the CPU time (user + system) are read by GNU time (``%M %U %S``) around the
    command: the rusage of a child forked from this process (``getrusage``, ``os.wait4``) counts
    this process's own pages, shared before the child's exec, so every command would report this
    benchmark's size. NaN without it."""
    with tempfile.TemporaryDirectory() as d:
        peak_file = Path(d) / "peak"
        full = [_TIME, "-f", "%M %U %S", "-o", str(peak_file), *cmd] if _TIME else list(cmd)
        t = time.perf_counter()
        p = subprocess.run(full, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        wall = time.perf_counter() - t
        try:
            kb, user, system = peak_file.read_text().split()[-3:]
            peak, cpu = float(kb) / 1024.0, float(user) + float(system)
        except (OSError, ValueError):
            peak = cpu = float("nan")
    return wall, peak, p.returncode, p.stderr[-400:], cpu


def startup(quick: bool, fig_dir) -> Section:
    sec = Section("5. Start-up: whole processes, interleaved with the floor and the scipy scripts")
    rounds = 1 if quick else 5  # quick: a smoke check of the section (CI), not numbers
    exe = Path(sys.executable).parent / "granjax"
    cli = [str(exe)] if exe.exists() else [sys.executable, "-m", "granjax.cli"]
    times: dict = {}
    cpus: dict = {}  # CPU seconds (user + system) of each process
    rss: dict = {}
    ratios: dict = {k: [] for k in TARGETS}
    after: list = []  # the 200-profile process less the import process, per round
    fails = []
    compile_rows = []
    fit_compile = []  # (start, end) of each program the cold single-scene process compiled
    with tempfile.TemporaryDirectory(prefix="granjax_startup_") as tmp:
        tmp = Path(tmp)
        inp = write_inputs(tmp)
        base = {k: v for k, v in os.environ.items() if k != "GRANJAX_CACHE_DIR"}
        base["PYTHONPATH"] = str(ROOT) + os.pathsep + base.get("PYTHONPATH", "")
        warm = dict(base, GRANJAX_CACHE_DIR=str(tmp / "warm-cache"))
        cmds = {
            "floor": ([sys.executable, "-c", "import jax; jax.numpy.zeros(1).block_until_ready()"], base),
            "help": (cli + ["--help"], base),
            "validate": (cli + ["validate", str(inp["scene"])], base),
            "fit_warm": (cli + ["fit", str(inp["scene"]), "--out", str(tmp / "o-warm"), "--no-plots", "-q"], warm),
            "fit_cold": None,  # a fresh cache each round
            "scipy_script": ([sys.executable, str(HERE / "scipy_fit_script.py"), str(inp["csv"]), "--out",
                              str(tmp / "o-scipy")], base),
            "batch_warm": (cli + ["fit", str(inp["batch"]), "--out", str(tmp / "o-batch"), "--no-plots", "-q",
                                  "--no-progress"], warm),
            "scipy_loop": ([sys.executable, str(HERE / "scipy_loop_script.py"), str(inp["table"]), "--out",
                            str(tmp / "o-loop.csv")], base),
            "validate_batch": (cli + ["validate", str(inp["batch"])], base),
            "import_fit": ([sys.executable, "-c", "import granjax.scene._driver, granjax.fit, jax; "
                            "jax.numpy.zeros(1).block_until_ready()"], base),
        }
        # warm the cache once (and record the compile times of a cold process)
        for name, extra in (("fit", inp["scene"]), ("batch", inp["batch"])):
            stats = tmp / f"compile-{name}.json"
            env = dict(warm, GRANJAX_COMPILE_STATS=str(stats))
            _run(cli + ["fit", str(extra), "--out", str(tmp / f"o-prime-{name}"), "--no-plots", "-q",
                        "--no-progress"], env)
            if stats.exists():
                for prog in json.loads(stats.read_text()).get("programs", []):
                    compile_rows.append([f"{name} scene", prog["name"], f"{prog['compile_s']:.2f} s",
                                         f"{prog['bytes'] / 1e6:.2f} MB"])
                    if name == "fit":
                        fit_compile.append((prog["start"], prog["end"]))
        for r in range(rounds):
            this = {}
            for name, spec in cmds.items():
                if name == "fit_cold":
                    cache = tmp / f"cold-cache-{r}"
                    spec = (cli + ["fit", str(inp["scene"]), "--out", str(tmp / "o-cold"), "--no-plots", "-q"],
                            dict(base, GRANJAX_CACHE_DIR=str(cache)))
                wall, mem, rc, err, cpu = _run(*spec)
                if rc != 0:
                    fails.append(f"{name}: exit {rc}: {err.strip()[-200:]}")
                times.setdefault(name, []).append(wall)
                cpus.setdefault(name, []).append(cpu)
                rss[name] = max(rss.get(name, 0.0), mem)
                this[name] = wall
                if name == "fit_cold":
                    shutil.rmtree(tmp / f"cold-cache-{r}", ignore_errors=True)
            for k, (ref, _) in TARGETS.items():
                ratios[k].append(this[k] / this[ref])
            ratios.setdefault("fit_warm_vs_scipy", []).append(this["fit_warm"] / this["scipy_script"])
            ratios.setdefault("floor_vs_scipy_loop", []).append(this["floor"] / this["scipy_loop"])
            ratios.setdefault("import_fit_vs_scipy_loop", []).append(this["import_fit"] / this["scipy_loop"])
            after.append(this["batch_warm"] - this["import_fit"])
        agree = _agreement(tmp)
        notebooks = None if quick else _notebooks(3, tmp / "notebook-cache", base)
    med = {k: st.median(v) for k, v in times.items()}
    cpu_cold = _median_finite(cpus.get("fit_cold", []))  # None without GNU time
    rmed = {k: st.median(v) for k, v in ratios.items()}
    sec.text(
        f"Whole processes on this machine, {rounds} interleaved rounds (each round runs every command "
        "once, ratios taken within a round; medians shown, with the lowest and highest round: the median of "
        "the ratios need not be the ratio of the medians). The floor is `python -c \"import jax; "
        "jax.numpy.zeros(1).block_until_ready()\"`. The scene is a 40-layer symmetric Couette profile "
        "with error bars (fixed seed); the batch one table of 200 profiles of 30 layers. `cold` runs "
        "with a fresh `GRANJAX_CACHE_DIR` every round; `warm` reuses one. The scipy script fits the "
        "same model from the same 10 starts (`benchmarks/scipy_fit_script.py`); the scipy loop fits "
        "each of the 200 profiles once from the same start (`benchmarks/scipy_loop_script.py`).")
    names = {"floor": "floor (import jax)", "help": "granjax --help", "validate": "granjax validate SCENE",
             "fit_warm": "granjax fit SCENE --no-plots, warm cache", "fit_cold": "the same, empty cache",
             "scipy_script": "scipy script (one fit, 10 starts)", "batch_warm": "granjax fit, 200 profiles, warm",
             "scipy_loop": "scipy loop over the 200 profiles",
             "validate_batch": "granjax validate of the 200-profile scene (no JAX)",
             "import_fit": "import of what granjax fit loads (granjax.scene, JAX)"}
    rows = []
    for k, label in names.items():
        target = TARGETS.get(k)
        ratio = (f"{rmed[k]:.2f}x {target[0]}, rounds {min(ratios[k]):.2f}-{max(ratios[k]):.2f} "
                 f"(target <= {target[1]:g}x: {'met' if rmed[k] <= target[1] else 'MISSED'})") if target else ""
        rows.append([label, fmt_time(med[k]), f"{rss[k]:.0f} MB", ratio])
    sec.table(["process", "wall time (median)", "peak RSS", "ratio (median of rounds)"], rows)
    sec.text(f"granjax fit, warm, against the scipy script: {rmed['fit_warm_vs_scipy']:.2f}x.")
    left = med["scipy_loop"] - med["import_fit"]
    budget = (f"the imports alone take {rmed['import_fit_vs_scipy_loop']:.2f}x the whole scipy loop process"
              if left <= 0 else f"after the imports that leaves {fmt_time(left)} for everything else")
    sec.text(
        "The floor of the 200-profile target: a process that only imports JAX takes "
        f"{rmed['floor_vs_scipy_loop']:.2f}x the scipy loop process (which imports only numpy and scipy), "
        f"one that imports what `granjax fit` loads {rmed['import_fit_vs_scipy_loop']:.2f}x. Everything "
        "after those imports (reading and checking the table, loading the compiled batch program, the "
        f"200 fits, writing result.json and the CSVs) takes about {fmt_time(st.median(after))} (median "
        "over rounds of the 200-profile process less the import process); reading and checking the "
        f"table alone, as a process of its own without JAX, takes {fmt_time(med['validate_batch'])}, "
        "the interpreter start and pandas included. For 1.0x the whole process would have to "
        f"end within the scipy loop's {fmt_time(med['scipy_loop'])}: {budget}. The in-process batch "
        "throughput against a scipy loop is section 3.")
    if compile_rows:
        sec.text("Programs compiled by a cold process (`GRANJAX_COMPILE_STATS`): trace, lowering and XLA "
                 "compilation of each, and the size of its serialised executable (what a warm process loads).")
        sec.table(["process", "program", "compile", "executable"], compile_rows)
        if fit_compile:
            span = max(e for _, e in fit_compile) - min(s for s, _ in fit_compile)
            total = sum(e - s for s, e in fit_compile)
            cpu_warm = _median_finite(cpus["fit_warm"])
            cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
            # everything of the cold process but its compiles: the rounds' median less the span of
            # the priming run's compiles (an estimate: the span is from that one run)
            rest = med["fit_cold"] - span
            allowed = max(5.0 * med["floor"] - rest, 0.0)
            cpu_text = ""
            if cpu_cold is not None and cpu_warm is not None:
                cpu_bound = cpu_cold / cores / med["floor"]
                overlap = (", so more overlap alone cannot reach the target: less compile work can"
                           if cpu_bound > 5.0 else ": more overlap could reach it")
                cpu_text = (f" The cold process uses {cpu_cold:.2f} s of CPU in its {med['fit_cold']:.2f} s "
                            f"({cpu_cold / med['fit_cold']:.2f} of the {cores} cores it may use, on "
                            f"average; the warm one {cpu_warm:.2f} s of CPU): with every core busy all "
                            f"the time it could not end before {cpu_cold / cores:.2f} s "
                            f"({cpu_bound:.2f}x the floor){overlap}.")
            sec.text(
                f"The cold fit's floor: its {len(fit_compile)} programs (the solver and the post-fit "
                f"quantities) compile at once, in {span:.2f} s of wall time (their own durations, each "
                f"slowed by the other, add up to {total:.2f} s), {span / med['floor']:.2f}x the floor "
                f"on their own.{cpu_text} Everything but the compiles takes about {rest:.2f} s (the cold "
                "rounds' median less the compile span of the priming run), so for 5x the compiles "
                f"would have to end within {allowed:.2f} s, {allowed / span:.0%} of their span. That is "
                "XLA's time for the programs' few hundred small kernels (XLA:CPU lowers and compiles "
                "each fusion on its own); the floor itself is the import of JAX (with ml_dtypes 0.7.0, "
                "which granjax no longer installs, that import took 0.9 s longer).")
    if agree is not None:
        sec.text(f"granjax's and the scipy script's best-fit values agree to {agree:.1e} (relative).")
    _report_notebooks(sec, notebooks)
    if fails:
        sec.text("Problems: " + "; ".join(fails))
    sec.headline.update({f"{k}_s": v for k, v in med.items()})
    sec.headline.update({f"ratio_{k}": v for k, v in rmed.items()})
    sec.headline["batch_after_imports_s"] = st.median(after)
    sec.headline["fit_cold_cpu_s"] = cpu_cold
    return sec


def _notebooks(rounds: int, cache: Path, env: dict):
    """Wall time of each notebook run whole, warm, with its floors; None without nbclient.

    Returns ``{"rounds": {name: [seconds per round]}, "cells": {name: [(median seconds, first
    line of the cell)]}, "failed": [...]}``; names are the notebooks' stems plus ``kernel`` (an
    empty notebook) and ``imports`` (the first code cell of the first notebook alone)."""
    try:
        import nbclient
        import nbformat
    except ImportError:
        return None
    from datetime import datetime

    paths = sorted((ROOT / "notebooks").glob("*.ipynb"))
    if not paths:
        return None
    first = nbformat.read(paths[0], as_version=4)
    imports = next(c.source for c in first.cells if c.cell_type == "code")
    books = {"kernel": nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("pass")]),
             "imports": nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(imports)])}
    books.update({p.stem: nbformat.read(p, as_version=4) for p in paths})
    kernel_env = dict(env, GRANJAX_CACHE_DIR=str(cache))
    times = {k: [] for k in books}
    cells: dict = {}
    failed = []

    def stamp(text):
        return datetime.fromisoformat(text.replace("Z", "+00:00"))

    for r in range(rounds + 1):  # round 0 primes the cache (compiles), unreported
        for name, book in books.items():
            nb = copy.deepcopy(book)  # a fresh copy each run
            client = nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                                             resources={"metadata": {"path": str(ROOT)}})
            t = time.perf_counter()
            try:
                client.execute(env=kernel_env)  # the kernel's environment (jupyter_client)
            except Exception as exc:  # noqa: BLE001 - reported in the section, not raised
                failed.append(f"{name}: {type(exc).__name__}: {str(exc).strip()[-200:]}")
                continue
            if r == 0:
                continue
            times[name].append(time.perf_counter() - t)
            for i, cell in enumerate(c for c in nb.cells if c.cell_type == "code"):
                e = cell.metadata.get("execution", {})
                if "iopub.execute_input" in e and "shell.execute_reply" in e:
                    dt = (stamp(e["shell.execute_reply"]) - stamp(e["iopub.execute_input"])).total_seconds()
                    line = (cell.source.strip().splitlines() or [""])[0]
                    cells.setdefault(name, {}).setdefault(i, [line, []])[1].append(dt)
    top = {name: sorted(((st.median(ts), line) for line, ts in per.values()), reverse=True)
           for name, per in cells.items()}
    return {"rounds": {k: v for k, v in times.items() if v}, "cells": top, "failed": failed}


def _report_notebooks(sec: Section, nb) -> None:
    if nb is None:
        sec.text("Notebooks: not measured (`--quick`, or nbclient is not installed).")
        return
    rows = []
    med = {k: st.median(v) for k, v in nb["rounds"].items()}
    for name, ts in nb["rounds"].items():
        if name in ("kernel", "imports"):
            continue
        biggest = "; ".join(f"{t:.1f} s `{line[:48]}`" for t, line in nb["cells"].get(name, [])[:3])
        verdict = "met" if med[name] <= NOTEBOOK_TARGET_S else "MISSED"
        rows.append([name, f"{med[name]:.1f} s", f"{min(ts):.1f}-{max(ts):.1f} s",
                     f"<= {NOTEBOOK_TARGET_S:g} s: {verdict}", biggest])
    n = len(next(iter(nb["rounds"].values()), []))
    sec.text(
        f"Notebooks, run whole in a fresh kernel with a warm cache ({n} interleaved rounds after a "
        "priming run; wall time from the kernel's start to its shutdown). Each notebook pays the "
        f"kernel's start ({med.get('kernel', float('nan')):.1f} s, an empty notebook) and its first "
        f"cell's imports (JAX, granjax, pandas, matplotlib: {med.get('imports', float('nan')):.1f} s "
        "with the kernel's start); the largest cells are the medians over rounds of the cells' own "
        "times.")
    sec.table(["notebook", "run all (median)", "rounds", "target", "largest cells"], rows)
    if nb["failed"]:
        sec.text("Notebook problems: " + "; ".join(nb["failed"]))
    sec.headline["notebooks_s"] = med


def _median_finite(values):
    """The median of the finite values, or None (no GNU time: every CPU time is NaN)."""
    finite = [v for v in values if math.isfinite(v)]
    return st.median(finite) if finite else None


def _agreement(tmp: Path):
    try:
        g = json.loads((tmp / "o-warm" / "result.json").read_text())["parameters"]
        s = json.loads((tmp / "o-scipy" / "result.json").read_text())["values"]
        return max(abs(g[k]["value"] - s[k]) / max(abs(s[k]), 1.0) for k in ("log_v0", "lam", "lam_star"))
    except (OSError, KeyError, ValueError):
        return None
