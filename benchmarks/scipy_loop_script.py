"""A plain scipy loop over the profiles of one table: what a lab would write instead of granjax.

    python benchmarks/scipy_loop_script.py profiles.csv --out results.csv

Reads the CSV (columns profile_id, n, v, v_err), fits every profile with the symmetric Couette
recursion (the tridiagonal system of `scipy_fit_script.py`, solved with
scipy.linalg.solve_banded) for log_v0, lam, lam_star with scipy.optimize.least_squares (trf,
bounds, finite-difference Jacobian) from one start, and writes one row per profile.
Standalone on purpose: numpy and scipy only.
"""

import argparse
import csv
import sys
from collections import defaultdict

import numpy as np
from scipy.optimize import least_squares

from scipy_fit_script import residuals  # the same model as the one-fit script


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("csv")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    rows = defaultdict(list)
    with open(args.csv, newline="") as f:
        for r in csv.DictReader(f):
            rows[r["profile_id"]].append((int(r["n"]), float(r["v"]), float(r["v_err"])))
    out = []
    for pid, pts in rows.items():
        pts.sort()
        n = np.array([p[0] for p in pts])
        v = np.array([p[1] for p in pts])
        e = np.array([p[2] for p in pts])
        lv = float(np.log(v[0]))
        lower, upper = [lv - 20, 0.02, 0.02], [lv + 20, 200.0, 200.0]
        with np.errstate(all="ignore"):
            res = least_squares(residuals, np.clip([lv, 6.0, 1.0], lower, upper), args=(n, v, e),
                                bounds=(lower, upper), method="trf")
        cov = np.linalg.pinv(res.jac.T @ res.jac)
        out.append([pid, *res.x, *np.sqrt(np.diag(cov)), 2 * res.cost, res.success])
    with open(args.out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["profile_id", "log_v0", "lam", "lam_star", "log_v0_err", "lam_err", "lam_star_err", "chi2",
                    "success"])
        w.writerows(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
