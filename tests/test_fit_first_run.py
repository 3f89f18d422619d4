"""The Levenberg-Marquardt first run paused for the retry in bounded fits (``_least_squares._lm``).

A parameter running towards its bound makes the first run (MINPACK's column scaling) crawl; the
retry (damping in the internal coordinates) is tried after ``FIRST_RUN_STEPS`` and kept where it
converges no higher than the paused run, else the first run resumes. Checked: the crawl on the bundled DEM data is
cut short with the same answer (bit for bit, and no worse than scipy's bounded ``trf``); a resumed
first run gives the unpaused fit bit for bit; unbounded fits never pause; ``vmap`` over starts
gives each member's own fit.
"""

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize

import granjax  # noqa: F401  (x64)
from granjax.fit import Param, load_nist
from granjax.fit import _least_squares as L

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHEAR = ROOT / "fits" / "dem_shear_U0.1"
NIST = pathlib.Path(__file__).parent / "data" / "nist_strd"


def _joint_data():
    """The LAMMPS U = 0.1 run's velocity and density tables, with simple error bars."""
    vel = np.loadtxt(SHEAR / "shear_U0.1_P2_L35_velocity.csv", delimiter=",", skiprows=1)
    den = np.loadtxt(SHEAR / "shear_U0.1_P2_L35_density.csv", delimiter=",", skiprows=1)
    n, v = vel[:, 0], vel[:, 1]
    nr, rho = den[:, 0], den[:, 1]
    return n, v, 0.05 * np.abs(v) + 1e-5, nr, rho, np.full_like(rho, 0.02)


def _joint(p, n, v, sv, nr, rho, sr, xp=jnp):
    """(velsol) for the velocity and (delta), (phisol) for the density, one shared lam."""
    log_v = p["log_v0"] - n / p["lam_star"] - n * (n + 1) / (2 * p["lam"])
    rho_model = p["rho_cp"] * (1 - p["a"] * xp.exp(-nr / p["lam"]))
    return xp.concatenate([(v - xp.exp(log_v)) / sv, (rho - rho_model) / sr])


BOUNDS = {"log_v0": (-12.0, 2.0), "lam": (0.02, 200.0), "lam_star": (0.02, 200.0), "rho_cp": (0.3, 1.0),
          "a": (0.0, 1.0)}


def _joint_params(lam0, v):
    start = {"log_v0": float(np.log(v[0])), "lam": lam0, "lam_star": 1.0, "rho_cp": 0.6, "a": 0.2}
    return {k: Param(start[k], min=lo, max=hi) for k, (lo, hi) in BOUNDS.items()}


def _fit(residuals, params, args, first_run, **options):
    _, args, layout, opts, x0 = L.prepare(params, args, **L.fit_options(options))
    return L._core(residuals, layout, dataclasses.replace(opts, first_run=first_run), x0, args, None)


@pytest.mark.parametrize("lam0", [2.0, 0.5, 10.0])
@pytest.mark.slow
def test_crawl_to_a_bound_is_cut_short_with_the_same_answer(lam0):
    data = _joint_data()
    params = _joint_params(lam0, data[1])
    full = _fit(_joint, params, data, None)
    paused = _fit(_joint, params, data, L.FIRST_RUN_STEPS)
    # the unpaused first run crawls through its whole budget (lam towards its bound 200)
    assert int(full.n_steps) >= 1000
    assert int(paused.n_steps) < 300
    assert bool(full.converged) and bool(paused.converged)
    # both keep the retry's fit: the same computation, the same bits
    assert float(paused.chi2) == float(full.chi2)
    assert {k: float(x) for k, x in paused.values.items()} == {k: float(x) for k, x in full.values.items()}
    assert float(paused.values["lam"]) == 200.0 and float(paused.values["a"]) == 0.0

    # independent reference: scipy's bounded trf (exact Jacobian by finite differences) from the same start
    names = list(BOUNDS)

    def r(x):
        return _joint(dict(zip(names, x)), *data, xp=np)

    x0 = [float(params[k].value) for k in names]
    ref = optimize.least_squares(r, x0, bounds=([BOUNDS[k][0] for k in names], [BOUNDS[k][1] for k in names]),
                                 method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=20000)
    chi2_ref = float(np.sum(ref.fun ** 2))
    assert float(paused.chi2) <= chi2_ref * (1 + 1e-9)
    assert abs(float(paused.chi2) - chi2_ref) <= 1e-6 * chi2_ref


def _bounded_nist(name, start):
    """A NIST problem with each parameter whose start and certified value are positive bounded
    below by 0 (a sign constraint, far from the solution)."""
    p = load_nist(NIST / f"{name}.dat")
    k = len(p.certified_values)
    st = p.starts[start - 1]
    params = {f"b{i + 1}": Param(st[i], min=0.0) if st[i] > 0 and p.certified_values[i] > 0 else Param(st[i])
              for i in range(k)}

    def residuals(values, x, y):
        return y - p.model(tuple(values[f"b{i + 1}"] for i in range(k)), x)

    return p, params, residuals, (jnp.asarray(p.x), jnp.asarray(p.y))


@pytest.mark.slow
def test_a_resumed_first_run_is_the_unpaused_fit():
    # MGH09 from start 1 with sign constraints: the first run needs about 100 steps and is
    # paused; the retry does not converge below it, and the first run resumes where it stopped
    p, params, residuals, args = _bounded_nist("MGH09", 1)
    full = _fit(residuals, params, args, None, absolute_sigma=False, max_steps=3000)
    paused = _fit(residuals, params, args, L.FIRST_RUN_STEPS, absolute_sigma=False, max_steps=3000)
    assert int(full.n_steps) > L.FIRST_RUN_STEPS
    assert int(paused.n_steps) > int(full.n_steps)  # the retry's steps were spent, then the resume
    assert float(paused.chi2) == float(full.chi2)
    for k in params:
        assert float(paused.values[k]) == float(full.values[k])
        assert float(paused.stderr[k]) == float(full.stderr[k])
    values = np.array([float(paused.values[f"b{i + 1}"]) for i in range(len(params))])
    lre = -np.log10(np.abs(values - p.certified_values) / np.abs(p.certified_values))
    assert lre.min() >= 6


@pytest.mark.slow
def test_unbounded_fits_never_pause():
    # MGH10 from start 1: its first run takes its whole budget; without bounds nothing is paused
    p = load_nist(NIST / "MGH10.dat")
    params = {f"b{i + 1}": Param(v) for i, v in enumerate(p.starts[0])}

    def residuals(values, x, y):
        return y - p.model(tuple(values[f"b{i + 1}"] for i in range(3)), x)

    args = (jnp.asarray(p.x), jnp.asarray(p.y))
    full = _fit(residuals, params, args, None, absolute_sigma=False)
    early = _fit(residuals, params, args, 5, absolute_sigma=False)
    assert int(full.n_steps) > 1000
    assert int(early.n_steps) == int(full.n_steps)
    assert float(early.chi2) == float(full.chi2)


@pytest.mark.slow
def test_vmap_over_starts_gives_each_members_fit():
    data = _joint_data()
    starts = [2.0, 0.5, 10.0, 50.0]  # the last converges before the pause
    _, args, layout, opts, _ = L.prepare(_joint_params(1.0, data[1]), data, **L.fit_options({}))
    x0s = jnp.stack([L.prepare(_joint_params(s, data[1]), data, **L.fit_options({}))[4] for s in starts])
    batch = jax.vmap(lambda x0: L._core(_joint, layout, opts, x0, args, None))(x0s)
    for i, s in enumerate(starts):
        one = _fit(_joint, _joint_params(s, data[1]), data, L.FIRST_RUN_STEPS)
        assert int(batch.n_steps[i]) == int(one.n_steps)
        assert bool(batch.converged[i]) == bool(one.converged)
        np.testing.assert_allclose(float(batch.chi2[i]), float(one.chi2), rtol=1e-12)
        for k in BOUNDS:
            np.testing.assert_allclose(float(batch.values[k][i]), float(one.values[k]), rtol=1e-9, atol=1e-12)
