"""Independent high-precision references for the Couette model (mpmath), used by the tests.

Nothing here calls granjax: the symmetric recursion is solved by a tridiagonal (Thomas)
elimination at 50 significant digits, which has no float underflow, and the discrete equations
are evaluated directly from their definitions in physics.md §1.
"""

import mpmath as mp
import numpy as np

mp.mp.dps = 50


def coupling(n, lam, lam_star):
    """c_n = s exp(-n/lam), s = exp(-1/lam_star)."""
    return mp.exp(-mp.mpf(1) / lam_star - mp.mpf(n) / lam)


def symmetric_log_v(n_max, lam, lam_star, *, wall_at=None, extra=300):
    """ln v_n, n = 0..n_max, of v_n = c_n (v_{n-1} + v_{n+1}), v_0 = 1, v_K = 0.

    K = wall_at, or n_max + extra (a far wall standing in for the semi-infinite solid).
    Thomas elimination of -c_n v_{n-1} + v_n - c_n v_{n+1} = 0, n = 1..K-1.
    """
    lam, lam_star = mp.mpf(lam), mp.mpf(lam_star)
    K = wall_at if wall_at is not None else n_max + extra
    m = K - 1  # unknowns v_1 .. v_{K-1}
    c = [coupling(k, lam, lam_star) for k in range(1, m + 1)]
    # forward sweep: v_k = alpha_k v_{k+1} + beta_k
    alpha = [mp.mpf(0)] * m
    beta = [mp.mpf(0)] * m
    prev_a, prev_b = mp.mpf(0), mp.mpf(1)  # v_0 = 0 * v_1 + 1
    for i in range(m):
        denom = 1 - c[i] * prev_a
        alpha[i] = c[i] / denom
        beta[i] = c[i] * prev_b / denom
        prev_a, prev_b = alpha[i], beta[i]
    v = [mp.mpf(0)] * (m + 2)
    v[0] = mp.mpf(1)
    v[m + 1] = mp.mpf(0)
    for i in range(m - 1, -1, -1):
        v[i + 1] = alpha[i] * v[i + 2] + beta[i]
    out = []
    for k in range(n_max + 1):
        out.append(mp.log(v[k]) if v[k] > 0 else mp.mpf("-inf"))
    return out


def to_float(xs):
    return np.array([float(x) for x in xs])
