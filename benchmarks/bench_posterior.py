"""Posterior sampling (section 7): granjax's NUTS (``granjax.fit.sample``) against emcee on the
same likelihood, time per effective sample.

Both sample the posterior of the Couette 3-parameter problem of section 2 (40 layers, symmetric
model, 3 % errors) under the Gaussian likelihood exp(-chi2/2), flat priors inside the bounds
(``lam``, ``lam_star`` >= 0.05): granjax from its JAX residuals, emcee from the NumPy residuals a
user would write for it (``_baselines``, the banded solve of the symmetric model), started as
emcee's documentation suggests, in a small ball around the least-squares optimum. Effective
sample sizes are granjax's rank-normalised bulk ESS (Vehtari et al. 2021), minimised over the
parameters, with emcee's walkers taken as chains (as ``arviz.from_emcee`` does); emcee's own
integrated autocorrelation time gives a second ESS for it. Wall times are after compilation (the
granjax row's first call, trace + XLA compile + run, is reported apart).
"""

from __future__ import annotations

import time

import numpy as np

from granjax.fit import _diagnostics, least_squares, sample

from . import _baselines
from . import _fit_problems as P
from ._common import Section, fmt_time


def _min_ess(draws: dict) -> float:
    return min(_diagnostics.ess_bulk(np.asarray(d)) for d in draws.values())


def _run_granjax(prob, num_warmup, num_samples, num_chains):
    kw = dict(args=prob.gj_args, num_warmup=num_warmup, num_samples=num_samples,
              num_chains=num_chains)
    t0 = time.perf_counter()
    sample(prob.gj_residuals, prob.params, key=0, **kw)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    post = sample(prob.gj_residuals, prob.params, key=1, **kw)
    wall = time.perf_counter() - t0
    return {"post": post, "first": first, "wall": wall, "ess": _min_ess(post.draws),
            "draws": num_chains * num_samples, "evals": int(post.n_leapfrog.sum()),
            "divergences": int(post.divergences.sum())}


def _run_emcee(prob, fit, n_walkers, n_steps, burn):
    import emcee

    lower, upper = prob.lower, prob.upper

    def log_prob(p):
        if np.any(p <= lower) or np.any(p >= upper):
            return -np.inf
        r = _baselines.couette_velocity_residuals(p, *prob.np_args)
        return -0.5 * float(r @ r)

    x_hat = np.array([float(fit.values[n]) for n in prob.names])
    sd = np.array([float(fit.stderr[n]) for n in prob.names])
    rng = np.random.default_rng(0)
    p0 = x_hat + 1e-2 * sd * rng.normal(size=(n_walkers, x_hat.size))
    sampler = emcee.EnsembleSampler(n_walkers, x_hat.size, log_prob)
    sampler.random_state = np.random.RandomState(1).get_state()  # reproducible moves
    t0 = time.perf_counter()
    sampler.run_mcmc(p0, n_steps)
    wall = time.perf_counter() - t0
    chain = sampler.get_chain(discard=burn)  # (steps, walkers, dim)
    draws = {n: chain[:, :, k].T for k, n in enumerate(prob.names)}
    tau = np.max(sampler.get_autocorr_time(discard=burn, tol=0))
    kept = chain.shape[0] * n_walkers
    return {"draws_dict": draws, "wall": wall, "ess": _min_ess(draws), "ess_tau": kept / tau,
            "draws": kept, "evals": n_walkers * n_steps,
            "accept": float(np.mean(sampler.acceptance_fraction))}


def posterior(quick: bool, fig_dir) -> Section:
    sec = Section("7. Posterior sampling: granjax NUTS against emcee, time per effective sample")
    prob = P.couette3()
    fit = least_squares(prob.gj_residuals, prob.params, args=prob.gj_args)
    if quick:
        nuts = dict(num_warmup=200, num_samples=300, num_chains=4)
        ens = dict(n_walkers=16, n_steps=1500, burn=500)
    else:
        nuts = dict(num_warmup=1000, num_samples=1000, num_chains=4)
        ens = dict(n_walkers=32, n_steps=10_000, burn=2000)
    g = _run_granjax(prob, **nuts)
    e = _run_emcee(prob, fit, **ens)
    per_g, per_e = g["wall"] / g["ess"], e["wall"] / e["ess"]
    sec.text(
        f"{prob.name} ({prob.note}). granjax: `sample` with {nuts['num_chains']} chains of "
        f"{nuts['num_warmup']} warmup and {nuts['num_samples']} kept draws (NUTS, window "
        "adaptation, all chains in one vmapped, jitted call); its wall time includes the "
        "least-squares fit it starts from (compiled already) and the warmup. emcee: "
        f"{ens['n_walkers']} walkers, {ens['n_steps']} steps (stretch move), the first "
        f"{ens['burn']} discarded, wall time of `run_mcmc`. Same run, same machine.")
    summary = g["post"].summary(diagnostics="granjax")
    rows = [
        ["granjax NUTS", fmt_time(g["first"]), fmt_time(g["wall"]), g["draws"], f"{g['ess']:.0f}",
         "", g["evals"], fmt_time(per_g), f"{per_e / per_g:.1f}x",
         f"{summary['r_hat'].max():.4f}", f"{g['divergences']} divergent"],
        ["emcee", "", fmt_time(e["wall"]), e["draws"], f"{e['ess']:.0f}", f"{e['ess_tau']:.0f}",
         e["evals"], fmt_time(per_e), "1.0x",
         f"{max(_diagnostics.r_hat(d) for d in e['draws_dict'].values()):.4f}",
         f"acceptance {e['accept']:.2f}"],
    ]
    sec.table(["sampler", "first call", "wall (compiled)", "draws", "min bulk ESS",
               "ESS (emcee tau)", "log-density evals", "time / effective sample",
               "speed-up", "max r_hat", "note"], rows)
    sec.text("Log-density evaluations of the kept draws: leapfrog steps for NUTS (each one "
             "value and gradient "
             "of the JAX model), model calls for emcee. Posterior sd against the least-squares "
             "error bars (granjax): " + ", ".join(
                 f"{n} {summary.loc[n, 'sd'] / float(fit.stderr[n]):.3f}" for n in prob.names) + ".")
    wells = _two_wells(sec, quick)
    sec.headline = {"granjax_time_per_ess_s": per_g, "emcee_time_per_ess_s": per_e,
                    "speedup": per_e / per_g, "granjax_first_call_s": g["first"],
                    "granjax_min_ess": g["ess"], "emcee_min_ess": e["ess"],
                    "two_wells_weight_error": wells}
    return sec


def _two_wells(sec, quick):
    """Two separated modes (``_fit_problems.two_wells``): the weight of the right well from NUTS
    alone, replica exchange and emcee against quadrature, as a table of ``sec``; returns each
    sampler's error in that weight."""
    import emcee

    from granjax.fit import Param

    right, _ = P.two_wells_exact()
    params = {"x": Param(0.9, min=P.WELL_BOUNDS[0], max=P.WELL_BOUNDS[1])}
    n = 300 if quick else 1000
    rows, errors = [], {}
    for label, k in (("granjax NUTS", 1), ("granjax replica exchange, 6 replicas", 6)):
        sample(P.two_wells, params, key=0, temperatures=k, num_warmup=n, num_samples=n)
        t0 = time.perf_counter()
        post = sample(P.two_wells, params, key=1, temperatures=k, num_warmup=n, num_samples=n)
        wall = time.perf_counter() - t0
        d = post.draws["x"]
        w = (d > 0).mean(axis=1)
        errors[label] = float((d > 0).mean() - right)
        rows.append([label, fmt_time(wall), d.size, f"{(d > 0).mean():.3f}",
                     " ".join(f"{v:.2f}" for v in w), f"{_diagnostics.r_hat(d):.4f}",
                     f"{int(post.divergences.sum())} divergent"])
    lo, hi = P.WELL_BOUNDS

    def log_prob(p):
        return -np.inf if not lo < p[0] < hi else P.two_wells_np(p[0])

    walkers, steps = 16, (3 * n)
    p0 = 1.0 + 0.01 * np.random.default_rng(0).normal(size=(walkers, 1))
    sampler = emcee.EnsembleSampler(walkers, 1, log_prob)
    sampler.random_state = np.random.RandomState(1).get_state()
    t0 = time.perf_counter()
    sampler.run_mcmc(p0, steps)
    wall = time.perf_counter() - t0
    d = sampler.get_chain(discard=steps // 3)[:, :, 0].T
    errors["emcee"] = float((d > 0).mean() - right)
    rows.append(["emcee (16 walkers, started in the right well)", fmt_time(wall), d.size,
                 f"{(d > 0).mean():.3f}", f"walkers {(d > 0).mean(axis=1).min():.2f}.."
                 f"{(d > 0).mean(axis=1).max():.2f}", f"{_diagnostics.r_hat(d):.4f}",
                 f"acceptance {np.mean(sampler.acceptance_fraction):.2f}"])
    sec.table(["sampler (two wells)", "wall", "draws", "weight of x > 0", "per chain", "r_hat",
               "note"], rows)
    sec.text(f"Two wells (benchmarks/_fit_problems.py `two_wells`): the weight of x > 0 is "
             f"{right:.4f} by quadrature. Every sampler starts in the right well (emcee in a "
             "small ball at x = 1, as its documentation suggests); 4 chains of "
             f"{n} warmup and {n} kept draws for granjax, {walkers} walkers of {steps} steps "
             "(the first third discarded) for emcee. Chains that never leave the right well "
             "agree with each other, so their r_hat is near 1 although the weight is wrong.")
    return errors
