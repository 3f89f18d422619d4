"""Regenerate profile.csv, flow.csv and h_stop.csv from parameters.toml (numpy only).

GENERATED data, all from one law: Forterre & Pouliquen's (2003) rational h_stop and flow rule
Fr = u / sqrt(g h cos theta) = beta h / h_stop, and velocity profiles that are the Bagnold
profile tied to that rule (docs/physics.md §2.4: no free amplitude), with Gaussian noise of the
relative sizes in parameters.toml. Lengths in mm, velocities in m/s. Not used by the fit.
Run ``python make_tables.py [OUT_DIR]`` (default: this folder); the output is deterministic.
"""
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _generated import Tables, published_rational_h_stop  # noqa: E402

tables = Tables(__file__)
law, gen = tables.spec["forterre_pouliquen_2003_glass"], tables.gen
h_stop = published_rational_h_stop(law, "L_mm")


def mean_velocity(theta, h):
    """The flow rule's u in m/s of a layer h mm thick at theta (h > h_stop)."""
    return law["beta"] * h / h_stop(theta) * np.sqrt(gen["g"] * h * 1e-3 * np.cos(theta))


rows = []
for i, (deg, h) in enumerate(gen["profiles"]):
    z = h * np.arange(1, gen["profile_points"] + 1) / gen["profile_points"]
    u = mean_velocity(math.radians(deg), h)
    v = (5.0 / 3.0) * u * (1.0 - (1.0 - z / h) ** 1.5)  # depth average u, surface 5/3 u
    err = gen["profile_rel_err"] * (5.0 / 3.0) * u
    noisy = v + err * tables.rng.standard_normal(v.size)
    rows += [f"p{i + 1}_{deg:g}deg_{h:g}mm,{deg:g},{h:g},{zz:.6g},{vv:.6g},{err:.4g}"
             for zz, vv in zip(z, noisy)]
tables.write("profile", "profile_id,theta_deg,h,z,v,v_err", rows)
deg = np.repeat(gen["flow_angles_deg"], len(gen["flow_h_over_h_stop"]))
th = np.radians(deg)
h = np.round(np.tile(gen["flow_h_over_h_stop"], len(gen["flow_angles_deg"])) * h_stop(th), 4)
tables.write_flows(deg, h, mean_velocity(th, h), gen["flow_rel_err"])
tables.write_curve("h_stop", gen["h_stop_angles_deg"], h_stop(np.radians(gen["h_stop_angles_deg"])),
                   gen["h_stop_rel_err"])
