"""The fit problems of the fitting benchmarks, each written twice: for granjax (JAX residuals)
and for scipy/lmfit (NumPy residuals, from ``_baselines`` where they exist).

Every synthetic data set is drawn from a fixed seed. Residuals are (model - data) / error for
the Couette problems (as in ``_baselines``) and (data - model) / error for the incline collapse
and NIST (granjax's own conventions); the sign does not change the minimum.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

import jax.numpy as jnp
import numpy as np
from scipy.linalg import solve_banded

from granjax import couette, incline
from granjax.fit import NIST_MODELS, Param, load_nist

from . import _baselines

NIST_DIR = Path(__file__).resolve().parent.parent / "tests" / "data" / "nist_strd"

# ------------------------------------------------------------------------------- Couette

N_LAYERS = 40
COUETTE_TRUTH = {"log_v0": 0.0, "lam": 10.0, "lam_star": 1.5}
COUETTE_START = {"log_v0": 0.2, "lam": 6.0, "lam_star": 1.0}
REL_ERR, FLOOR = 0.03, 1e-5  # sigma_v = sqrt((0.03 v)^2 + (1e-5 v_0)^2)
LOWER_LAM = 0.05
DENSITY_TRUTH = {"rho_cp": 0.62, "a": 0.3}
DENSITY_START = {"rho_cp": 0.6, "a": 0.2}
N_DENSITY = 20
RHO_ERR = 0.003


def couette_velocity_residuals(values, n, v, v_err):
    """granjax: symmetric Couette model at layers n = 0..N-1, residuals in linear space."""
    prof = couette.profile(n, lam=values["lam"], lam_star=values["lam_star"],
                           log_v0=values["log_v0"], fidelity="symmetric", n_layers=n.shape[-1])
    return (jnp.exp(prof.log_v) - v) / v_err


def couette_one_sided_residuals(values, n, v, v_err):
    """granjax: the closed-form one_sided model (an engine-only comparison)."""
    prof = couette.profile(n, lam=values["lam"], lam_star=values["lam_star"],
                           log_v0=values["log_v0"], fidelity="one_sided", n_layers=n.shape[-1])
    return (jnp.exp(prof.log_v) - v) / v_err


def couette_joint_residuals(values, n, v, v_err, nd, rho, rho_err):
    """granjax: velocity (symmetric) and density (phi = exp(-n/lam)) sharing lam."""
    rv = couette_velocity_residuals(values, n, v, v_err)
    phi = jnp.exp(-nd / values["lam"])
    rd = (couette.density(phi, rho_cp=values["rho_cp"], a=values["a"]) - rho) / rho_err
    return jnp.concatenate([rv, rd])


def true_velocity() -> np.ndarray:
    n = np.arange(N_LAYERS)
    return np.exp(np.asarray(couette.profile(n, fidelity="symmetric", **COUETTE_TRUTH).log_v))


def velocity_sigma(v_true: np.ndarray) -> np.ndarray:
    return np.sqrt((REL_ERR * v_true) ** 2 + (FLOOR * np.exp(COUETTE_TRUTH["log_v0"])) ** 2)


def couette_batch(count: int, seed: int = 2024):
    """``count`` noisy copies of the true profile: (n, v, sigma), each of shape (count, N)."""
    v_true = true_velocity()
    sv = velocity_sigma(v_true)
    data = v_true + sv * np.random.default_rng(seed).normal(size=(count, N_LAYERS))
    n = np.tile(np.arange(N_LAYERS), (count, 1))
    return n, data, np.tile(sv, (count, 1))


def couette_params(names=("log_v0", "lam", "lam_star"), start=None):
    start = {**COUETTE_START, **DENSITY_START, **(start or {})}
    out = {}
    for k in names:
        if k in ("lam", "lam_star"):
            out[k] = Param(start[k], min=LOWER_LAM)
        elif k == "a":
            out[k] = Param(start[k], min=0.0, max=1.0)
        elif k == "rho_cp":
            out[k] = Param(start[k], min=0.0)
        else:
            out[k] = Param(start[k])
    return out


def symmetric_velocity_jac(p, n, v, v_err):
    """Exact Jacobian of ``_baselines.couette_velocity_residuals`` (symmetric) in p =
    (log_v0, lam, lam_star): A v = b with A tridiagonal, so dv/dp = A^-1 (dc * (v_-1 + v_+1))
    for lam and lam_star (one more banded solve with two right-hand sides) and dv/dlog_v0 = v."""
    log_v0, lam, lam_star = p
    n_max = int(n.max())
    v0 = np.exp(log_v0)
    k, c, ab, rhs = _baselines.symmetric_system(n_max, lam, lam_star, v0)
    vin = solve_banded((1, 1), ab, rhs)
    full = np.concatenate([[v0], vin, [0.0]])
    neigh = full[:-2] + full[2:]
    dc = np.stack([c * k / lam**2, c / lam_star**2], axis=1)
    dv = solve_banded((1, 1), ab, dc * neigh[:, None])
    dv = np.concatenate([np.zeros((1, 2)), dv[:n_max]], axis=0)[n]
    vv = np.concatenate([[v0], vin[:n_max]])[n]
    return np.column_stack([vv, dv]) / v_err[:, None]


def joint_jac(p, n, v, v_err, nd, rho, rho_err):
    log_v0, lam, lam_star, rho_cp, a = p
    jv = np.zeros((n.size, 5))
    jv[:, :3] = symmetric_velocity_jac((log_v0, lam, lam_star), n, v, v_err)
    e = np.exp(-nd / lam)
    jd = np.zeros((nd.size, 5))
    jd[:, 1] = -rho_cp * a * e * nd / lam**2
    jd[:, 3] = 1 - a * e
    jd[:, 4] = -rho_cp * e
    return np.concatenate([jv, jd / rho_err[:, None]])


def one_sided_np_residuals(p, n, v, v_err):
    return _baselines.couette_velocity_residuals(p, n, v, v_err, fidelity="one_sided")


def one_sided_np_jac(p, n, v, v_err):
    log_v0, lam, lam_star = p
    m = _baselines.one_sided_v(n, lam, lam_star, np.exp(log_v0))
    return np.column_stack([m, m * n * (n + 1) / (2 * lam**2), m * n / lam_star**2]) / v_err[:, None]


# ------------------------------------------------------------------------------- incline

G_MM = 9810.0  # mm/s^2
INCLINE_TRUTH = {"beta": 0.136, "mu_1": float(np.tan(np.radians(20.5))),
                 "mu_2": float(np.tan(np.radians(32.8))), "L": 1.6}
INCLINE_START = {"beta": 0.1, "mu_1": 0.33, "mu_2": 0.75, "L": 1.6}
INCLINE_BOUNDS = {"beta": (0.0, np.inf), "mu_1": (0.0, 0.40), "mu_2": (0.58, 2.0)}


def incline_residuals(values, theta, h, u, u_err):
    return incline.collapse_residuals(values, theta, h, u, u_err, family="rational", g=G_MM,
                                      convention="gh")


def incline_np_residuals(p, theta, h, u, u_err, L):
    beta, mu_1, mu_2 = p
    t = np.tan(theta)
    hs = L * (mu_2 - t) / (t - mu_1)
    scale = np.sqrt(G_MM * h)
    return (u / scale - beta * h / hs) / (u_err / scale)


def incline_np_jac(p, theta, h, u, u_err, L):
    beta, mu_1, mu_2 = p
    t = np.tan(theta)
    s = u_err / np.sqrt(G_MM * h)
    q = h / (L * (mu_2 - t))
    return np.column_stack([-q * (t - mu_1), beta * q, beta * q * (t - mu_1) / (mu_2 - t)]) / s[:, None]


def incline_data(seed: int = 7):
    """Flow-rule data, rational h_stop: 6 angles x 5 thicknesses, 3 % errors on u."""
    tr = INCLINE_TRUTH
    th_deg = np.repeat(np.array([22.0, 23.5, 25.0, 26.5, 28.0, 30.0]), 5)
    theta = np.radians(th_deg)
    t = np.tan(theta)
    hs = tr["L"] * (tr["mu_2"] - t) / (t - tr["mu_1"])
    h = hs * np.tile(np.array([1.5, 2.0, 3.0, 5.0, 8.0]), 6)
    u_true = tr["beta"] * h / hs * np.sqrt(G_MM * h)
    u_err = 0.03 * u_true
    u = u_true + u_err * np.random.default_rng(seed).normal(size=u_true.size)
    return theta, h, u, u_err


# ------------------------------------------------------------------------------- NIST

NIST_PROBLEMS = ("Misra1a", "Thurber", "MGH09", "BoxBOD")


def nist_residuals(values, x, y, model, k):
    return y - model(tuple(values[f"b{i + 1}"] for i in range(k)), x)


def _np_rational(num, den):
    def model(b, x):
        return np.polyval(b[:num][::-1], x) / np.polyval(np.concatenate([b[num:num + den][::-1], [1.0]]), x)

    return model


NIST_NP_MODELS = {
    "Misra1a": lambda b, x: b[0] * (1 - np.exp(-b[1] * x)),
    "BoxBOD": lambda b, x: b[0] * (1 - np.exp(-b[1] * x)),
    "Thurber": _np_rational(4, 3),
    "MGH09": lambda b, x: b[0] * (x**2 + x * b[1]) / (x**2 + x * b[2] + b[3]),
}


def nist_np_residuals(p, x, y, name):
    return y - NIST_NP_MODELS[name](np.asarray(p), x)


# ------------------------------------------------------------------------------- problems


@dataclasses.dataclass
class Problem:
    """One fit problem in both forms. ``reference``: the exact minimum (certified values for
    NIST; for the synthetic ones computed by MINPACK with the exact Jacobian, tight tolerances);
    ``truth``: the values the data were drawn from (certified values for NIST)."""

    name: str
    names: tuple[str, ...]
    gj_residuals: Callable
    gj_args: tuple
    params: dict
    np_residuals: Callable
    np_args: tuple
    x0: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    truth: np.ndarray
    np_jac: Callable | None = None
    absolute_sigma: bool = True
    max_steps: int | None = None
    reference: np.ndarray | None = None
    note: str = ""


def couette3() -> Problem:
    names = ("log_v0", "lam", "lam_star")
    n, v, sv = (a[0] for a in couette_batch(1, seed=11))
    return Problem(
        "Couette 3-par", names, couette_velocity_residuals,
        (jnp.asarray(n), jnp.asarray(v), jnp.asarray(sv)), couette_params(names),
        _baselines.couette_velocity_residuals, (n, v, sv),
        np.array([COUETTE_START[k] for k in names]),
        np.array([-np.inf, LOWER_LAM, LOWER_LAM]), np.full(3, np.inf),
        np.array([COUETTE_TRUTH[k] for k in names]), np_jac=symmetric_velocity_jac,
        note=f"{N_LAYERS} layers, symmetric, 3 % + {FLOOR:g} v_0 errors")


def couette3_one_sided() -> Problem:
    """The same data fitted with the closed-form one_sided model (isolates the engine)."""
    p = couette3()
    p.name = "Couette 3-par one_sided"
    p.gj_residuals = couette_one_sided_residuals
    p.np_residuals = one_sided_np_residuals
    p.np_jac = one_sided_np_jac
    p.note = "same data, closed-form one_sided model: engine cost without the recursion"
    return p


def couette5() -> Problem:
    names = ("log_v0", "lam", "lam_star", "rho_cp", "a")
    n, v, sv = (a[0] for a in couette_batch(1, seed=12))
    nd = np.arange(1, N_DENSITY + 1).astype(float)
    rho_true = DENSITY_TRUTH["rho_cp"] * (1 - DENSITY_TRUTH["a"] * np.exp(-nd / COUETTE_TRUTH["lam"]))
    rho_err = np.full(nd.size, RHO_ERR)
    rho = rho_true + rho_err * np.random.default_rng(13).normal(size=nd.size)
    truth = {**COUETTE_TRUTH, **DENSITY_TRUTH}
    start = {**COUETTE_START, **DENSITY_START}
    return Problem(
        "Couette 5-par joint", names, couette_joint_residuals,
        tuple(jnp.asarray(a) for a in (n, v, sv, nd, rho, rho_err)), couette_params(names),
        _baselines.couette_joint_residuals, (n, v, sv, nd, rho, rho_err),
        np.array([start[k] for k in names]),
        np.array([-np.inf, LOWER_LAM, LOWER_LAM, 0.0, 0.0]), np.array([np.inf] * 4 + [1.0]),
        np.array([truth[k] for k in names]), np_jac=joint_jac,
        note=f"velocity as above + {N_DENSITY} density layers, lam shared")


def incline3() -> Problem:
    names = ("beta", "mu_1", "mu_2")
    theta, h, u, u_err = incline_data()
    params = {k: Param(INCLINE_START[k], min=INCLINE_BOUNDS[k][0],
                       max=None if not np.isfinite(INCLINE_BOUNDS[k][1]) else INCLINE_BOUNDS[k][1])
              for k in names}
    params["L"] = Param(INCLINE_TRUTH["L"], vary=False)
    return Problem(
        "Incline collapse", names, incline_residuals,
        tuple(jnp.asarray(a) for a in (theta, h, u, u_err)), params,
        incline_np_residuals, (theta, h, u, u_err, INCLINE_TRUTH["L"]),
        np.array([INCLINE_START[k] for k in names]),
        np.array([INCLINE_BOUNDS[k][0] for k in names]), np.array([INCLINE_BOUNDS[k][1] for k in names]),
        np.array([INCLINE_TRUTH[k] for k in names]), np_jac=incline_np_jac,
        note="rational h_stop, 30 points, 3 % errors; L held (beta and L enter only as beta/L)")


def nist(name: str, start: int = 1) -> Problem:
    prob = load_nist(NIST_DIR / f"{name}.dat")
    k = len(prob.certified_values)
    names = tuple(f"b{i + 1}" for i in range(k))
    x0 = np.array(prob.starts[start - 1])
    cert = np.array(prob.certified_values)
    return Problem(
        f"NIST {name} s{start}", names, nist_residuals,
        (jnp.asarray(prob.x), jnp.asarray(prob.y), NIST_MODELS[name], k),
        {nm: Param(float(x0[i])) for i, nm in enumerate(names)},
        nist_np_residuals, (prob.x, prob.y, name), x0,
        np.full(k, -np.inf), np.full(k, np.inf), cert, absolute_sigma=False, max_steps=3000,
        reference=cert, note=f"{prob.y.size} points, start {start}, unweighted")


# ------------------------------------------------------------------------------- two wells

WELL_WIDTH = 0.2
WELL_BOUNDS = (-3.0, 3.0)


def two_wells(values):
    """A likelihood with two separated modes: chi2 = ((x^2 - 1) / 0.2)^2 + ((x - 2) / 2)^2, wells
    at x = -1 and +1 with 12.5 in -log L between them at x = 0, the right well the heavier (the
    second term); flat prior on [-3, 3]."""
    x = values["x"]
    return jnp.stack([(x**2 - 1) / WELL_WIDTH, (x - 2) / 2])


def two_wells_np(x):
    """The same, -chi2/2 of a NumPy float (for emcee)."""
    return -0.5 * (((x**2 - 1) / WELL_WIDTH) ** 2 + ((x - 2) / 2) ** 2)


def two_wells_exact() -> tuple[float, float]:
    """The posterior weight of the right well (x > 0) and the posterior mean, by quadrature."""
    from scipy import integrate

    lo, hi = WELL_BOUNDS

    def dens(x):
        return np.exp(two_wells_np(x))
    z = integrate.quad(dens, lo, hi, points=[-1, 0, 1])[0]
    right = integrate.quad(dens, 0, hi, points=[1])[0] / z
    mean = integrate.quad(lambda x: x * dens(x), lo, hi, points=[-1, 0, 1])[0] / z
    return right, mean
