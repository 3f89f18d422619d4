"""Regenerate h_stop.csv and flow.csv from parameters.toml (numpy only; not used by the fit).

GENERATED data: the offset flow rule and rational h_stop law of Weinhart et al. (2012), in
bead diameters (g = d = 1), with Gaussian noise of the relative sizes in parameters.toml.
Run ``python make_tables.py [OUT_DIR]`` (default: this folder); the output is deterministic.
"""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _generated import Tables, published_rational_h_stop  # noqa: E402

tables = Tables(__file__)
law, gen = tables.spec["weinhart_2012_dem"], tables.gen
h_stop = published_rational_h_stop(law, "A")  # lengths in d: L = A d


tables.write_curve("h_stop", gen["h_stop_angles_deg"], h_stop(np.radians(gen["h_stop_angles_deg"])),
                   gen["h_stop_rel_err"])
deg = np.repeat(gen["flow_angles_deg"], len(gen["flow_h_over_h_stop"]))
th = np.radians(deg)
h = np.round(np.tile(gen["flow_h_over_h_stop"], len(gen["flow_angles_deg"])) * h_stop(th), 3)
fr = law["beta"] * h / h_stop(th) - law["Gamma"]  # the offset rule
tables.write_flows(deg, h, fr * np.sqrt(h * np.cos(th)), gen["flow_rel_err"])
