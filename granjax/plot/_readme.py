"""The README figures: one Couette and one incline figure from the example data in ``fits/``.

Run ``python -m granjax.plot --readme-figures docs/figures``. The fits here are the ones the
notebooks walk through (01_couette_fit, 02_incline_collapse), in compact form.
"""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pandas as pd

from .. import couette, incline
from ._common import new_figure
from ._couette import couette_density, couette_velocity
from ._data import find_table
from ._incline import incline_collapse, incline_h_stop

SQRT_GD = r"$\sqrt{g d}$"


def couette_example(root=None):
    """Joint one-sided fit of the DEM shear run U = 0.1 (velocity band + density, shared lam).

    Errors (the tables have none): velocity 10 % of v combined with the creep noise (the
    scatter of layers n >= 12); density the scatter of layers n >= 5. Only the shear band (v
    above 10x the creep noise) enters the velocity fit: the creep floor is not part of the
    paper's model. Returns a dict of arrays and the FitResult.
    """
    from ..fit import Param, least_squares

    vel = pd.read_csv(find_table(["n", "v"], prefer=["U0.1", "velocity"], root=root))
    den = pd.read_csv(find_table(["n", ("rho", "solid_fraction")], prefer=["U0.1", "density"], root=root))
    n, v = vel["n"].to_numpy(float), vel["v"].to_numpy(float)
    nr = den["n"].to_numpy(float)
    rho = den["rho" if "rho" in den else "solid_fraction"].to_numpy(float)
    noise = float(np.std(v[n >= 12]))
    sv = np.hypot(0.1 * v, noise)
    sr = np.full_like(rho, np.std(rho[nr >= 5]))
    band = v > 10 * noise

    def residuals(p, n, v, sv, nr, rho, sr):
        log_v = p["log_v0"] - n / p["lam_star"] - n * (n + 1) / (2 * p["lam"])
        phi = jnp.exp(-nr / p["lam"])
        return jnp.concatenate([(v - jnp.exp(log_v)) / sv,
                                (rho - couette.density(phi, rho_cp=p["rho_cp"], a=p["a"])) / sr])

    params = {"log_v0": Param(np.log(v[0]), min=-12, max=2), "lam": Param(2.0, min=0.05, max=50),
              "lam_star": Param(0.5, min=0.02, max=50), "rho_cp": Param(0.6, min=0.3, max=1.0),
              "a": Param(0.2, min=0.0, max=1.0)}
    fit = least_squares(residuals, params, args=(n[band], v[band], sv[band], nr, rho, sr))
    return {"n": n, "v": v, "sv": sv, "band": band, "nr": nr, "rho": rho, "sr": sr}, fit


def couette_figure(root=None):
    data, fit = couette_example(root)
    val = {k: float(x) for k, x in fit.values.items()}
    grid = np.arange(0.0, data["n"].max() + 1)
    models = {}
    for fid in ("one_sided", "symmetric"):
        p = couette.profile(grid, lam=val["lam"], lam_star=val["lam_star"], log_v0=val["log_v0"],
                            fidelity=fid)
        models[f"fit ({fid.replace('_', '-')})" if not models else fid] = (grid, np.asarray(p.v))
    fig = new_figure(figsize=(10.5, 4.6))[0]
    fig.clear()
    gs = fig.add_gridspec(2, 2, height_ratios=(3, 1.2), width_ratios=(1.1, 1))
    ax_v = fig.add_subplot(gs[0, 0])
    ax_r = fig.add_subplot(gs[1, 0], sharex=ax_v)
    ax_d = fig.add_subplot(gs[:, 1])
    couette_velocity(data["n"], data["v"], v_err=data["sv"], model=models, v_unit=SQRT_GD,
                     label="DEM shear, U = 0.1", fitted=data["band"], ax=(ax_v, ax_r))
    ax_v.tick_params(labelbottom=False)
    phi = np.exp(-grid / val["lam"])
    couette_density(data["nr"], data["rho"], rho_err=data["sr"],
                    model=(grid, val["rho_cp"] * (1 - val["a"] * phi)), rho_cp=val["rho_cp"],
                    lam=val["lam"], lam_err=float(fit.stderr["lam"]), rho_name="solid fraction",
                    ax=ax_d)
    fig.suptitle("Couette: velocity band and density next to the moving wall (one joint fit)",
                 fontsize="medium")
    return fig


def incline_example(root=None, *, family="rational"):
    """Flow-rule fit of the DEM chute runs: Fr = beta h / h_stop(theta).

    Flowing layers identify only xi = h_stop/beta, so the fit is done for xi (beta = 1), then
    beta is bracketed by the runs: a run that stopped needs beta xi(theta) >= h, one that kept
    flowing beta xi(theta) < h. The geometric mean of the bracket is used and the fit repeated
    with beta held there. Errors: 5 % of u, rescaled by the fit's reduced chi2
    (``absolute_sigma=False``). Steady runs only: |relative KE change| < 0.1 and u > 0.
    Returns (data dict with the bracket, FitResult).
    """
    from ..fit import Param, least_squares

    flows = pd.read_csv(find_table(["theta_deg", "h", "u"], prefer=["flows"], root=root))
    ke = flows["ke_rel_change_last_30tau"].to_numpy(float) if "ke_rel_change_last_30tau" in flows \
        else np.zeros(len(flows))
    u = flows["u"].to_numpy(float)
    steady = (u > 0) & (np.abs(ke) < 0.1)
    th = np.radians(flows["theta_deg"].to_numpy(float))
    h = flows["h"].to_numpy(float)

    def residuals(p, th, h, u, ue):
        return incline.collapse_residuals(p, th, h, u, ue, family=family, g=1.0, convention="gh")

    args = (th[steady], h[steady], u[steady], 0.05 * u[steady])

    def run(beta, start):
        params = {"beta": Param(beta, vary=False), "mu_1": Param(start[0], min=0.2, max=0.4),
                  "mu_2": Param(start[1], min=0.45, max=3.0),
                  "L": Param(start[2], min=1e-3, max=1e3)}
        return least_squares(residuals, params, args=args, absolute_sigma=False)

    xi = run(1.0, (0.37, 0.8, 20.0))
    xi_at = np.asarray(incline.h_stop(jnp.asarray(th), family=family,
                                      **{k: xi.values[k] for k in ("mu_1", "mu_2", "L")}))
    flowing = u > 0
    lo = float(np.max(h[~flowing] / xi_at[~flowing])) if (~flowing).any() else 0.0
    hi = float(np.min(h[flowing] / xi_at[flowing]))
    beta = float(np.sqrt(lo * hi)) if 0 < lo < hi else hi / 2
    v = {k: float(xi.values[k]) for k in ("mu_1", "mu_2", "L")}
    fit = run(beta, (v["mu_1"], v["mu_2"], beta * v["L"]))
    return {"theta": th, "h": h, "u": u, "steady": steady, "family": family,
            "beta_bracket": (lo, hi)}, fit


def incline_figure(root=None):
    data, fit = incline_example(root)
    val = {k: float(x) for k, x in fit.values.items()}
    fig, (a1, a2) = new_figure(1, 2, figsize=(10.5, 4.2))
    s = data["steady"]
    incline_collapse(data["theta"][s], data["h"][s], data["u"][s], family=data["family"],
                     params=val, beta=val["beta"], ax=a1)
    a1.set_title("master-curve collapse (steady DEM runs)", fontsize="medium")
    u = data["u"]
    incline_h_stop(fit, family=data["family"], flowing=(data["theta"][u > 0], data["h"][u > 0]),
                   stopped=(data["theta"][~(u > 0)], data["h"][~(u > 0)]), ax=a2)
    lo, hi = data["beta_bracket"]
    a2.set_title(f"h_stop(θ) with 1σ band; β = {val['beta']:.2f} from the stop runs "
                 f"({lo:.2f}–{hi:.2f})", fontsize="small")
    fig.suptitle("Incline: flow rule Fr = β h / h_stop(θ), rational family", fontsize="medium")
    return fig


def write_readme_figures(out_dir, root=None) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, make in (("couette.png", couette_figure), ("incline.png", incline_figure)):
        path = out / name
        make(root).savefig(path, dpi=90)
        paths.append(path)
    return paths
