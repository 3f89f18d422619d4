"""Couette model benchmarks: fidelity (error of each level against the next, time per profile)
and scaling with the number of layers (time and compiled memory against N)."""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp

from granjax import couette
from granjax.couette import _core_jit

from ._common import Section, fmt_time, median_time

NOISE_LEVELS = (0.01, 0.05, 0.10)
FLOOR = 1e-3  # compare where v > 1e-3 v_0: below that real data are noise


def _grid_fn(fidelity, n_layers):
    n = jnp.arange(n_layers)
    m = n_layers - 1 + 128

    def one(lam, lam_star):
        return _core_jit(n, lam, lam_star, 0.0, fidelity=fidelity, m=m, wall=False,
                         n_layers=n_layers)

    return jax.jit(jax.vmap(one))


def _max_rel_error(lv, lv_ref, ok):
    """max over layers with v_ref > FLOOR v_0 of |v / v_ref - 1|; NaN where ref does not exist."""
    mask = lv_ref > np.log(FLOOR)
    err = np.where(mask, np.abs(np.expm1(lv - lv_ref)), 0.0).max(axis=-1)
    return np.where(ok, err, np.nan)


def fidelity(quick: bool, fig_dir) -> Section:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sec = Section("1. Fidelity: error against the next level, time per profile")
    k = 5 if quick else 21
    lams = np.logspace(-1, 2, k)
    stars = np.logspace(-1, 1.3, k)
    L, S = np.meshgrid(lams, stars, indexing="ij")
    n_layers = 40
    out = {}
    times = {}
    for fid in couette.FIDELITIES:
        f = _grid_fn(fid, n_layers)
        args = (jnp.asarray(L.ravel()), jnp.asarray(S.ravel()))
        res = f(*args)
        out[fid] = res
        times[fid] = median_time(lambda: f(*args), repeats=3 if quick else 7) / L.size
    lv = {f: np.asarray(out[f].log_v).reshape(k, k, -1) for f in out}
    ok = {f: np.asarray(out[f].exists).reshape(k, k) for f in out}
    pairs = [("one_sided", "symmetric"), ("one_sided", "coupled"), ("symmetric", "coupled")]
    errs = {}
    for a, b in pairs:
        errs[(a, b)] = _max_rel_error(lv[a], lv[b], ok[b] & ok[a])
    sec.text(
        f"Grid: {k} x {k} values of lam in [0.1, 100] and lam_star in [0.1, 20], {n_layers} layers; "
        f"error = max over layers with v > {FLOOR:g} v_0 of |v/v_ref - 1|. A fidelity is good enough "
        "for data with relative noise e where its error against the next level is below e."
    )
    rows = []
    for a, b in pairs:
        e = errs[(a, b)]
        valid = np.isfinite(e)
        shares = [f"{100 * np.mean(e[valid] < lvl):.0f} %" for lvl in NOISE_LEVELS]
        rows.append([f"{a} vs {b}", f"{100 * valid.mean():.0f} %", float(np.nanmedian(e)), float(np.nanmax(e)), *shares])
    sec.table(
        ["comparison", "both exist", "median error", "max error", *[f"good for {int(100 * l)} % noise" for l in NOISE_LEVELS]],
        rows,
    )
    sec.table(
        ["fidelity", "time per profile (vmapped grid)", "exists on grid"],
        [[f, fmt_time(times[f]), f"{100 * ok[f].mean():.0f} %"] for f in couette.FIDELITIES],
    )
    sec.headline["time_per_profile"] = {f: times[f] for f in times}

    fig, axes = plt.subplots(1, 3, figsize=(13, 4), constrained_layout=True)
    for ax, (a, b) in zip(axes, pairs):
        e = errs[(a, b)]
        im = ax.pcolormesh(lams, stars, np.log10(np.maximum(e, 1e-16)).T, shading="auto", vmin=-12, vmax=0, cmap="viridis")
        cs = ax.contour(lams, stars, np.nan_to_num(e, nan=10).T, levels=list(NOISE_LEVELS), colors=["w", "orange", "r"])
        ax.clabel(cs, fmt={l: f"{int(100 * l)}%" for l in NOISE_LEVELS}, fontsize=8)
        bad = ~np.isfinite(e)
        if bad.any():
            ax.contourf(lams, stars, bad.T.astype(float), levels=[0.5, 1.5], colors="lightgrey")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(r"$\lambda$ (layers)")
        ax.set_ylabel(r"$\lambda_*$ (layers)")
        ax.set_title(f"{a} vs {b}", fontsize=10)
    fig.colorbar(im, ax=axes, label="log10 max relative error in v (grey: no solution)")
    path = fig_dir / "fidelity_error.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    sec.figures.append(path.name)
    return sec


def scaling(quick: bool, fig_dir) -> Section:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sec = Section("4. Scaling with the number of layers N")
    sizes = [10, 100, 1000] if quick else [10, 100, 1000, 10_000, 100_000]
    rows = []
    data = {f: ([], [], []) for f in couette.FIDELITIES}
    for fid in couette.FIDELITIES:
        for N in sizes:
            n = jnp.arange(N)
            f = jax.jit(lambda lam, ls, n=n, N=N, fid=fid: _core_jit(n, lam, ls, 0.0, fidelity=fid, m=N - 1 + 128, wall=False, n_layers=N))
            compiled = f.lower(2.0, 1.0).compile()
            mem = compiled.memory_analysis()
            mem_bytes = (mem.temp_size_in_bytes + mem.output_size_in_bytes) if mem is not None else float("nan")
            reps = 3 if (quick or N >= 10_000) else 7
            t = median_time(lambda: f(2.0, 1.0), repeats=reps, min_time=0.02)
            data[fid][0].append(N)
            data[fid][1].append(t)
            data[fid][2].append(mem_bytes)
            rows.append([fid, N, fmt_time(t), f"{mem_bytes / 1e6:.2f} MB"])
    sec.table(["fidelity", "N", "time per profile (median)", "XLA temp + output memory"], rows)
    slopes = {}
    for fid, (ns, ts, ms) in data.items():
        big = np.array(ns) >= (100 if quick else 1000)
        slopes[fid] = (
            float(np.polyfit(np.log(np.array(ns)[big]), np.log(np.array(ts)[big]), 1)[0]),
            float(np.polyfit(np.log(np.array(ns)[big]), np.log(np.array(ms)[big]), 1)[0]),
        )
    sec.text(
        f"Log-log slopes for N >= {100 if quick else 1000} (1 = O(N)): "
        + "; ".join(f"{f}: time {s[0]:.2f}, memory {s[1]:.2f}" for f, s in slopes.items())
    )
    sec.headline["scaling_slopes"] = slopes
    sec.headline["time_N"] = {f: dict(zip(data[f][0], data[f][1])) for f in data}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for fid, (ns, ts, ms) in data.items():
        axes[0].loglog(ns, ts, "o-", label=fid)
        axes[1].loglog(ns, np.array(ms) / 1e6, "o-", label=fid)
    for ax in axes:
        ref = np.array(sizes, float)
        ax.set_xlabel("layers N")
        ax.legend()
    axes[0].loglog(ref, data["symmetric"][1][-1] * ref / ref[-1], "k:", label="O(N)")
    axes[0].set_ylabel("time per profile (s)")
    axes[1].set_ylabel("compiled memory (MB)")
    path = fig_dir / "scaling.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    sec.figures.append(path.name)
    return sec
