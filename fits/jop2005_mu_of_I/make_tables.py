"""Regenerate flow.csv and h_stop.csv from parameters.toml (numpy only; not used by the fit).

GENERATED data. flow.csv: steady uniform mu(I) flows (Jop, Forterre & Pouliquen), i.e. the
Bagnold solution u_mean = (2/5) (I/d) sqrt(phi g cos theta) h^{3/2} with mu(I(theta)) = tan theta
(docs/physics.md §2.3), computed from the mu(I) constants and NOT from a flow rule. h_stop.csv:
the rational h_stop law with mu_1 = mu_s, mu_2 = mu_s + delta_mu and Forterre & Pouliquen's L.
Gaussian noise of the relative sizes in parameters.toml. Lengths in mm, velocities in m/s.
Run ``python make_tables.py [OUT_DIR]`` (default: this folder); the output is deterministic.
"""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _generated import Tables, rational_h_stop  # noqa: E402

tables = Tables(__file__)
mui, gen = tables.spec["jop_2005_mu_of_I_glass"], tables.gen
mu_s, mu_2, i_0 = mui["mu_s"], mui["mu_s"] + mui["delta_mu"], mui["I_0"]
d, ell = mui["bead_diameter_mm"], tables.spec["forterre_pouliquen_2003_glass"]["L_mm"]


def h_stop(theta):
    return rational_h_stop(theta, mu_s, mu_2, ell)  # mu(I) has no h_stop: F&P's L, mu_1 = mu_s


deg, h = (a.ravel() for a in np.meshgrid(gen["flow_angles_deg"], gen["flow_h_mm"], indexing="ij"))
keep = h > gen["flow_min_h_over_h_stop"] * h_stop(np.radians(deg))
deg, h = deg[keep], h[keep]
th = np.radians(deg)
t = np.tan(th)
inertial = i_0 * (t - mu_s) / (mu_2 - t)  # mu(I) = tan theta
phi_g_cos = gen["solid_fraction"] * gen["g"] * np.cos(th)
u = 0.4 * inertial / (d * 1e-3) * np.sqrt(phi_g_cos) * (h * 1e-3) ** 1.5  # m/s
tables.write_flows(deg, h, u, gen["flow_rel_err"])
tables.write_curve("h_stop", gen["h_stop_angles_deg"], h_stop(np.radians(gen["h_stop_angles_deg"])),
                   gen["h_stop_rel_err"])
