"""A plain scipy script doing the fit that `granjax fit` does on the start-up benchmark's scene.

    python benchmarks/scipy_fit_script.py velocity.csv --out DIR

Reads the CSV (columns n, v, v_err), fits the symmetric Couette recursion (the tridiagonal
system -c_n v_{n-1} + v_n - c_n v_{n+1} = 0, c_n = exp(-1/lam_star - n/lam), v_0 given, 128 tail
layers, solved with scipy.linalg.solve_banded) for log_v0, lam, lam_star with
scipy.optimize.least_squares (trf, bounds, finite-difference Jacobian) from the same 10 starts as
granjax's Couette scenes (the given start and a 3 x 3 grid in lam, lam_star), keeps the best, and
writes DIR/result.json with values, standard errors (from J^T J at the optimum) and chi2.
Standalone on purpose: numpy and scipy only, as a user would write it.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.linalg import solve_banded
from scipy.optimize import least_squares

TAIL = 128


def velocity(n_max, lam, lam_star, v0):
    m = n_max + TAIL
    k = np.arange(1, m + 1)
    c = np.exp(-1.0 / lam_star - k / lam)
    ab = np.zeros((3, m))
    ab[0, 1:] = -c[:-1]
    ab[1, :] = 1.0
    ab[2, :-1] = -c[1:]
    rhs = np.zeros(m)
    rhs[0] = c[0] * v0
    return np.concatenate([[v0], solve_banded((1, 1), ab, rhs)[:n_max]])


def residuals(p, n, v, v_err):
    log_v0, lam, lam_star = p
    return (velocity(int(n.max()), lam, lam_star, np.exp(log_v0))[n] - v) / v_err


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("csv")
    ap.add_argument("--out", required=True)
    ap.add_argument("--lam", type=float, default=6.0)
    ap.add_argument("--lam-star", type=float, default=1.0)
    args = ap.parse_args(argv)
    data = np.genfromtxt(args.csv, delimiter=",", names=True)
    n, v, v_err = data["n"].astype(int), data["v"], data["v_err"]
    lv = float(np.log(v[np.argmin(n)]))
    lower, upper = [lv - 20, 0.02, 0.02], [lv + 20, 200.0, 200.0]
    starts = [(args.lam, args.lam_star)] + [(a, b) for a in (0.7, 5.0, 100.0) for b in (0.4, 3.0, 100.0)]
    best = None
    for lam, lam_star in starts:
        x0 = np.clip([lv, lam, lam_star], lower, upper)
        with np.errstate(all="ignore"):
            res = least_squares(residuals, x0, args=(n, v, v_err), bounds=(lower, upper), method="trf")
        if np.isfinite(res.cost) and (best is None or res.cost < best.cost):
            best = res
    cov = np.linalg.pinv(best.jac.T @ best.jac)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = ("log_v0", "lam", "lam_star")
    result = {
        "values": dict(zip(names, best.x.tolist())),
        "stderr": dict(zip(names, np.sqrt(np.diag(cov)).tolist())),
        "chi2": float(2 * best.cost),
        "dof": int(n.size - 3),
        "success": bool(best.success),
    }
    (out / "result.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
