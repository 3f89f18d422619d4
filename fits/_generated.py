"""Shared plumbing of the ``fits/*/make_tables.py`` generators (numpy only; not used by the fit).

Each generator computes a published law with numpy, independently of granjax, adds Gaussian
noise from a fixed seed and writes plain CSV tables (no comment lines: the notebooks and plots
read them with a bare ``pandas.read_csv``); the folder's README, parameters.toml and scene.toml
say that they are GENERATED. ``python make_tables.py [OUT_DIR]`` writes into OUT_DIR (default:
the generator's folder).
"""
import math
import sys
import tomllib
from pathlib import Path

import numpy as np


def tangents(*degrees):
    """tan of angles given in degrees (friction coefficients of published angles)."""
    return [math.tan(math.radians(x)) for x in degrees]


def rational_h_stop(theta, mu_1, mu_2, length):
    """Forterre & Pouliquen's rational family: L (mu_2 - tan theta) / (tan theta - mu_1)."""
    t = np.tan(theta)
    return length * (mu_2 - t) / (t - mu_1)


def published_rational_h_stop(law, length_key):
    """h_stop(theta) of a paper's rational law: its delta_1_deg, delta_2_deg and length."""
    mu_1, mu_2 = tangents(law["delta_1_deg"], law["delta_2_deg"])
    return lambda theta: rational_h_stop(theta, mu_1, mu_2, law[length_key])


class Tables:
    """The folder's parameters.toml, its seeded noise and the writer of its tables."""

    def __init__(self, script):
        here = Path(script).resolve().parent
        self.out = Path(sys.argv[1]) if len(sys.argv) > 1 else here
        self.spec = tomllib.loads((here / "parameters.toml").read_text())
        self.gen = self.spec["generated"]
        self.rng = np.random.default_rng(self.gen["seed"])

    def noisy(self, values, rel_err):
        """``values`` with Gaussian noise of one-sigma ``rel_err * values``, and that sigma."""
        err = rel_err * np.asarray(values)
        return values + err * self.rng.standard_normal(err.size), err

    def write(self, name, header, rows):
        """``<name>.csv``: the header line and the rows."""
        (self.out / f"{name}.csv").write_text(header + "\n" + "\n".join(rows) + "\n")

    def write_curve(self, name, angles_deg, values, rel_err):
        """A curve (h_stop or h_start) against theta_deg, with noise and its error bars."""
        noisy, err = self.noisy(values, rel_err)
        self.write(name, f"theta_deg,{name},{name}_err",
                   [f"{a:g},{v:.6g},{e:.4g}" for a, v, e in zip(angles_deg, noisy, err)])

    def write_flows(self, angles_deg, h, u, rel_err):
        """flow.csv: depth-averaged velocities u of layers h at theta_deg, with noise."""
        noisy, err = self.noisy(u, rel_err)
        self.write("flow", "theta_deg,h,u,u_err",
                   [f"{a:g},{hh:.6g},{v:.6g},{e:.4g}" for a, hh, v, e in
                    zip(angles_deg, h, noisy, err)])
