"""Regenerate h_stop.csv, h_start.csv and flow.csv from parameters.toml (numpy only).

GENERATED data: the hysteresis law of Pouliquen & Forterre (2002) -- exponential h_stop, the
onset curve tied to it by delta_3 -- and the flow rule u / sqrt(g h cos theta) = beta h / h_stop,
in mm and m/s, with Gaussian noise of the relative sizes in parameters.toml. Not used by the fit.
Run ``python make_tables.py [OUT_DIR]`` (default: this folder); the output is deterministic.
"""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _generated import Tables, tangents  # noqa: E402

tables = Tables(__file__)
law, gen = tables.spec["pouliquen_forterre_2002_glass"], tables.gen
tan_1, tan_2, tan_3 = tangents(*(law[f"delta_{i}_deg"] for i in (1, 2, 3)))


def thickness(theta, threshold):
    """Invert tan theta = threshold + (tan_2 - tan_1) exp(-h/L) for h (mm)."""
    return law["L_mm"] * np.log((tan_2 - tan_1) / (np.tan(theta) - threshold))


for name, threshold in (("h_stop", tan_1), ("h_start", tan_3)):  # the onset curve: tan_3
    angles = gen[f"{name}_angles_deg"]
    tables.write_curve(name, angles, thickness(np.radians(angles), threshold),
                       gen["curve_rel_err"])
deg = np.repeat(gen["flow_angles_deg"], len(gen["flow_h_over_h_stop"]))
th = np.radians(deg)
hs = thickness(th, tan_1)
h = np.round(np.tile(gen["flow_h_over_h_stop"], len(gen["flow_angles_deg"])) * hs, 4)
u = law["beta"] * h / hs * np.sqrt(gen["g"] * h * 1e-3 * np.cos(th))  # h in mm, u in m/s
tables.write_flows(deg, h, u, gen["flow_rel_err"])
