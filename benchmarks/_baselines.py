"""The alternatives granjax is measured against, written the way a scipy user would write them.

The Couette symmetric recursion in NumPy: the tridiagonal system -c_n v_{n-1} + v_n - c_n v_{n+1} = 0
(n = 1..M, v_0 given, v_{M+1} = 0 a far wall standing in for the semi-infinite solid, the same
truncation granjax brackets) solved with scipy.linalg.solve_banded, in linear space (fine for the
benchmark's 40 layers, which stay far above the float64 underflow).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_banded

TAIL = 128


def symmetric_system(n_max: int, lam: float, lam_star: float, v0: float):
    """``(k, c, ab, rhs)``: layers 1..M, couplings, banded matrix and right-hand side."""
    m = n_max + TAIL
    k = np.arange(1, m + 1)
    c = np.exp(-1.0 / lam_star - k / lam)
    ab = np.zeros((3, m))
    ab[0, 1:] = -c[:-1]  # super-diagonal: row i, column i+1 -> -c_i
    ab[1, :] = 1.0
    ab[2, :-1] = -c[1:]  # sub-diagonal: row i+1, column i -> -c_{i+1}
    rhs = np.zeros(m)
    rhs[0] = c[0] * v0
    return k, c, ab, rhs


def symmetric_v(n_max: int, lam: float, lam_star: float, v0: float) -> np.ndarray:
    _, _, ab, rhs = symmetric_system(n_max, lam, lam_star, v0)
    v = solve_banded((1, 1), ab, rhs)
    return np.concatenate([[v0], v[:n_max]])


def one_sided_v(n: np.ndarray, lam: float, lam_star: float, v0: float) -> np.ndarray:
    return v0 * np.exp(-n / lam_star - n * (n + 1) / (2 * lam))


def couette_velocity_residuals(p, n, v, v_err, fidelity="symmetric"):
    """p = (log_v0, lam, lam_star); residuals (model - data) / error in linear space."""
    log_v0, lam, lam_star = p
    if fidelity == "symmetric":
        model = symmetric_v(int(n.max()), lam, lam_star, np.exp(log_v0))[n]
    else:
        model = one_sided_v(n, lam, lam_star, np.exp(log_v0))
    return (model - v) / v_err


def couette_joint_residuals(p, n, v, v_err, nd, rho, rho_err):
    """p = (log_v0, lam, lam_star, rho_cp, a): velocity and density share lam."""
    log_v0, lam, lam_star, rho_cp, a = p
    rv = couette_velocity_residuals((log_v0, lam, lam_star), n, v, v_err)
    rd = (rho_cp * (1 - a * np.exp(-nd / lam)) - rho) / rho_err
    return np.concatenate([rv, rd])
