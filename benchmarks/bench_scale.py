"""Scale-out benchmarks (section 8): ``fit_batch`` sharded over 1, 2 and 4 (forced CPU) devices,
and ``granjax fit-many`` with 1 and 2 dask workers against a shell loop of ``granjax fit``.

Every device count runs in its own process (``XLA_FLAGS=--xla_force_host_platform_device_count``
fixes the number of CPU devices when JAX starts); every fit-many or loop time is the wall time of
whole processes, measured in the same run as what it is compared with.

    python -m benchmarks.bench_scale devices N COUNT CHUNK MODEL OUT.npz [spmd]   # one process
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ._common import Section, fmt_time

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def _env(**extra):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "")
                                                       .split(os.pathsep) if p])
    env.pop("XLA_FLAGS", None)
    env.update(extra)
    return env


# --------------------------------------------------------------------------- one device count


def _devices_worker(n_devices, count, chunk, model, out, spmd=False):
    """In a process with ``n_devices`` CPU devices: fits/s of one Couette batch (eager
    ``fit_batch`` calls after the first; the default devices=None: all of them)."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    import granjax  # noqa: F401  (x64)
    from granjax.fit import fit_batch

    from . import _fit_problems as P
    from ._common import median_time

    assert len(jax.devices()) == n_devices, jax.devices()
    residuals = getattr(P, model)
    args = tuple(np.asarray(a) for a in P.couette_batch(count))
    chunk = {"none": None, "auto": "auto"}.get(chunk) or int(chunk)

    def run():
        return fit_batch(residuals, P.couette_params(), args, chunk_size=chunk)

    t0 = time.perf_counter()
    res = jax.block_until_ready(run())
    first = time.perf_counter() - t0
    t = median_time(run, repeats=3, warmup=0)
    report = {"devices": n_devices, "count": count, "first": first, "time": t,
              "converged": float(np.mean(np.asarray(res.converged))),
              "sharding": str(res.values["lam"].sharding)}
    np.savez(out, **{k: np.asarray(v) for k, v in res.values.items()},
             n_steps=np.asarray(res.n_steps))
    if spmd and n_devices > 1:
        # the alternative: plain jit of the one-device program with the batch sharded on entry
        # (XLA partitions the vmapped while_loop; its condition is reduced over all devices)
        sharded = NamedSharding(Mesh(np.array(jax.devices()), ("batch",)),
                                PartitionSpec("batch"))
        placed = tuple(jax.device_put(a, sharded) for a in args)
        plain = jax.jit(lambda a: fit_batch(residuals, P.couette_params(), a, chunk_size=None,
                                            devices=1), out_shardings=sharded)
        jax.block_until_ready(plain(placed))
        report["spmd_time"] = median_time(lambda: plain(placed), repeats=3, warmup=0)

        def whole():
            return fit_batch(residuals, P.couette_params(), placed, chunk_size=None)

        jax.block_until_ready(whole())
        report["shard_map_time"] = median_time(whole, repeats=3, warmup=0)
    print(json.dumps(report))


def _devices_run(n_devices, count, chunk, model, out, spmd):
    cmd = [sys.executable, "-m", "benchmarks.bench_scale", "devices", str(n_devices), str(count),
           str(chunk), model, str(out)] + (["spmd"] if spmd else [])
    env = _env(XLA_FLAGS=f"--xla_force_host_platform_device_count={n_devices}")
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"devices={n_devices}: exit {p.returncode}: {p.stderr[-1500:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- fit-many vs a loop


def _timed(cmd, env, shell=False):
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, shell=shell,
                       executable="/bin/bash" if shell else None)
    return time.perf_counter() - t0, p.returncode, (p.stderr or p.stdout)[-600:]


def _values(folder: Path) -> dict:
    return {k: p["value"] for k, p in json.loads((folder / "result.json").read_text())
            ["parameters"].items()}


RUNS = ("loop", "many1", "many2")


def _many_vs_loop(scenes, tmp: Path, tag):
    """Wall times of the shell loop and of fit-many with 1 and 2 workers over ``scenes``, each
    with its own compilation cache (``tmp/cache-<run>``: empty the first time a run is made,
    filled by that run the second), and whether every scene's parameter values agree bit for
    bit between them."""
    from granjax._many import folder_names

    cli = f"{shlex.quote(sys.executable)} -m granjax.cli"
    loop = "; ".join(f"{cli} fit {shlex.quote(s)} --out {shlex.quote(str(tmp / tag / 'loop' / n))}"
                     " --no-plots --no-progress -q || exit 1"
                     for s, n in zip(scenes, folder_names(scenes)))
    commands = {"loop": loop}
    for workers in (1, 2):
        commands[f"many{workers}"] = [
            sys.executable, "-m", "granjax.cli", "fit-many", *scenes, "--out",
            str(tmp / tag / f"many{workers}"), "--workers", str(workers), "--no-plots", "-q"]
    rows, fails = {}, []
    for run in RUNS:
        env = _env(GRANJAX_CACHE_DIR=str(tmp / f"cache-{run}"))
        rows[run], rc, err = _timed(commands[run], env, shell=run == "loop")
        if rc:
            fails.append(f"{run} ({tag}) exit {rc}: {err}")
    same = not fails and all(
        _values(tmp / tag / "loop" / n) == _values(tmp / tag / f"many{w}" / n)
        for n in folder_names(scenes) for w in (1, 2))
    return rows, same, fails


# --------------------------------------------------------------------------- the section


def scale(quick: bool, fig_dir: Path) -> Section:
    from .bench_fit import _plt
    from .bench_startup import write_inputs

    plt = _plt()
    sec = Section("8. Scale-out: a batch sharded over devices, many scenes over dask workers")
    model = "couette_one_sided_residuals" if quick else "couette_velocity_residuals"
    count, chunk = (1024, 256) if quick else (4096, "auto")
    counts = (1, 2) if quick else (1, 2, 4)
    runs, fails = [], []
    with tempfile.TemporaryDirectory(prefix="granjax_scale_") as tmp:
        tmp = Path(tmp)
        for n in counts:
            runs.append(_devices_run(n, count, chunk, model, tmp / f"dev{n}.npz",
                                     spmd=not quick and n > 1))
        saved = [dict(np.load(tmp / f"dev{n}.npz")) for n in counts]
        identical = all(np.array_equal(s[k], saved[0][k]) for s in saved[1:] for k in saved[0])

        if quick:  # the start-up scene of section 5 in its closed form (a shorter compile)
            scenes = []
            for k in (1, 2):
                (tmp / f"scene{k}").mkdir()
                scene = write_inputs(tmp / f"scene{k}")["scene"]
                scene.write_text(scene.read_text().replace('"symmetric"', '"one_sided"'))
                scenes.append(str(scene))
        else:
            scenes = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "fits").glob("*/scene.toml"))
        cold, same_cold, f = _many_vs_loop(scenes, tmp, "cold")
        fails += f
        warm = same_warm = None
        if not quick:
            warm, same_warm, f = _many_vs_loop(scenes, tmp, "warm")
            fails += f
        shutil.rmtree(tmp, ignore_errors=True)

    base = runs[0]["time"]
    label = "symmetric" if not quick else "one_sided (closed form)"
    sec.text(
        f"**Sharding.** {count:,} Couette 3-parameter fits ({label}, 40 layers, the data of "
        f"section 3) in one `fit_batch` call (`chunk_size={chunk!r}`), in a process with "
        f"{', '.join(map(str, counts))} CPU devices (`XLA_FLAGS=--xla_force_host_platform_device_count=N`; `devices=None`, "
        "i.e. all of them); time = median of 3 eager calls after the first (which includes the "
        f"compile). The machine has {os.cpu_count()} cores: the forced CPU devices share them, "
        "so this measures what sharding costs and what the cores give, not accelerator scaling. "
        "The pieces are the same at every device count (fit_batch's docstring), and the fitted "
        "values and steps are "
        + (f"**bit for bit identical** across {', '.join(map(str, counts))} devices." if identical else
           "**not** bit for bit identical across device counts (a regression).")
    )
    rows = []
    for r in runs:
        rows.append([r["devices"], fmt_time(r["first"]), fmt_time(r["time"]),
                     f"{r['count'] / r['time']:.0f}", f"{base / r['time']:.2f}x",
                     f"{100 * r['converged']:.1f} %"])
    sec.table(["devices", "first call (compile)", "time per call", "fits/s", "vs 1 device",
               "converged"], rows)
    spmd = [r for r in runs if "spmd_time" in r]
    if spmd:
        sec.text("Design choice, same processes, `chunk_size=None` (one vmap per device): "
                 "`jax.shard_map` (each device its own LM while_loop, no communication) against "
                 "plain `jax.jit` of the one-device program with the batch sharded on entry "
                 "(XLA's SPMD partitioning; the loop runs until the slowest member of the whole "
                 "batch has converged and its condition is reduced over all devices every step).")
        sec.table(["devices", "shard_map", "jit, sharded inputs", "jit / shard_map"],
                  [[r["devices"], fmt_time(r["shard_map_time"]), fmt_time(r["spmd_time"]),
                    f"{r['spmd_time'] / r['shard_map_time']:.2f}x"] for r in spmd])
    sec.text("The 100,000-profile batch on a GPU was not run: no GPU was lent to this run. "
             "The sharded program is the same on GPUs (one shard per device, each with its own "
             "LM loops).")

    n = len(scenes)
    what = ("Two copies of the start-up scene of section 5 (Couette, 40 layers, one_sided)"
            if quick else f"The {n} scenes of `fits/*/scene.toml`")
    sec.text(
        f"**Many scenes.** {what}, `--no-plots`, whole-process wall times: a shell loop of "
        "`granjax fit SCENE --out DIR` (one process per scene) against `granjax fit-many "
        "SCENE... --out DIR --workers W` (a dask LocalCluster of W worker processes; each "
        "imports JAX once and keeps its compiled programs for the scenes it fits). Each of the "
        "three has its own persistent compilation cache (`GRANJAX_CACHE_DIR`): cold = empty (a "
        "first run: every process compiles what it needs)"
        + ("." if quick else "; warm = the same command again, with the cache it filled.")
        + " Parameter values agree bit for bit between the loop and fit-many: "
        + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in
                    (("cold", same_cold), ("warm", same_warm)) if v is not None) + "."
    )
    table = []
    for name, times in (("cold", cold), ("warm", warm)):
        if times is None:
            continue
        for key, label in zip(RUNS, ("shell loop of granjax fit", "fit-many, 1 worker",
                                     "fit-many, 2 workers")):
            table.append([name, label, fmt_time(times[key]), f"{n / times[key]:.3f}",
                          f"{times['loop'] / times[key]:.2f}x"])
    sec.table(["cache", "run", "wall time", "scenes/s", "vs the loop"], table)
    for f in fails:
        sec.text(f"**Failure:** {f}")
    sec.headline.update({
        "fits_per_s": {r["devices"]: r["count"] / r["time"] for r in runs},
        "bit_identical_across_devices": identical,
        "scenes_per_s_cold": {k: n / v for k, v in cold.items()},
        **({"scenes_per_s_warm": {k: n / v for k, v in warm.items()}} if warm else {}),
        **({"spmd_over_shard_map": {r["devices"]: r["spmd_time"] / r["shard_map_time"]
                                    for r in spmd}} if spmd else {}),
    })

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), constrained_layout=True)
    axes[0].plot([r["devices"] for r in runs], [r["count"] / r["time"] for r in runs], "o-")
    axes[0].set_xticks(list(counts))
    axes[0].set_ylim(bottom=0)
    axes[0].set_xlabel("CPU devices (forced, sharing the cores)")
    axes[0].set_ylabel("fits per second")
    axes[0].set_title(f"fit_batch, {count:,} Couette profiles", fontsize=9)
    labels = ["loop", "fit-many 1", "fit-many 2"]
    for k, (name, times) in enumerate((("cold", cold), ("warm", warm))):
        if times is not None:
            axes[1].bar(np.arange(3) + 0.38 * k, [n / times[key] for key in RUNS], 0.38,
                        label=name)
    axes[1].set_xticks(np.arange(3) + 0.19 * (warm is not None), labels)
    axes[1].set_ylabel("scenes per second")
    axes[1].set_title(f"{n} scenes, whole processes", fontsize=9)
    axes[1].legend(fontsize=8)
    sec.figure(fig, fig_dir, "scale_out.png")
    return sec


if __name__ == "__main__":
    if sys.argv[1:2] == ["devices"]:
        a = sys.argv[2:]
        _devices_worker(int(a[0]), int(a[1]), a[2], a[3], a[4], spmd=a[5:] == ["spmd"])
    else:
        raise SystemExit(__doc__)
