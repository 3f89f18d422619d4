"""Values of granjax.couette against independent references (closed forms, mpmath)."""

import mpmath as mp
import numpy as np
import pytest

import granjax
from granjax import couette

from ._couette_ref import symmetric_log_v, to_float


def rel_err_log(got, ref):
    ref = np.asarray(ref, float)
    return np.max(np.abs(np.asarray(got) - ref) / np.maximum(np.abs(ref), 1.0))


# --------------------------------------------------------------------------- one-sided


@pytest.mark.parametrize("lam, lam_star", [(2.0, 0.4), (2.0, 4.5), (0.02, 0.02), (200.0, 200.0), (7.3, 0.9)])
def test_one_sided_equals_velsol(lam, lam_star):
    """(velsol): v_n = V0 exp[-(n + 1/2 + lam/lam_star)^2 / (2 lam)], V0 = v0 exp[(1/2 + lam/lam_star)^2/(2 lam)]."""
    n = np.arange(0, 400)
    log_v0 = 0.7
    p = couette.profile(n, lam=lam, lam_star=lam_star, log_v0=log_v0)
    L, Ls = mp.mpf(lam), mp.mpf(lam_star)
    b = mp.mpf(1) / 2 + L / Ls
    ref = [log_v0 + b**2 / (2 * L) - (k + b) ** 2 / (2 * L) for k in n]
    assert rel_err_log(p.log_v, to_float(ref)) < 1e-13
    np.testing.assert_allclose(p.phi, np.exp(-n / lam), rtol=1e-14)


# --------------------------------------------------------------------------- symmetric

SYMMETRIC_GRID = [
    (2.0, 0.4, 60),  # paper Fig. 2, weak coupling
    (2.0, 4.5, 60),  # paper Fig. 2, strong coupling
    (20.0, 2.28, 120),  # strong coupling just inside the existence boundary (lam_star* ~ 2.2887)
    (200.0, 1.56, 300),  # ditto at the top of the lam range (boundary ~ 1.5657)
    (0.02, 0.02, 50),
    (0.02, 200.0, 50),
    (200.0, 0.02, 200),
    (2.0, 1.0, 632),  # ln v reaches ~ -1e5, far below the float64 range
]


@pytest.mark.parametrize("lam, lam_star, n_max", SYMMETRIC_GRID)
def test_symmetric_against_mpmath(lam, lam_star, n_max):
    n = np.arange(n_max + 1)
    p = couette.profile(n, lam=lam, lam_star=lam_star, fidelity="symmetric")
    ref = to_float(symmetric_log_v(n_max, lam, lam_star))
    assert np.all(np.isfinite(p.log_v))
    assert bool(p.exists)
    assert rel_err_log(p.log_v, ref) < 1e-10
    if n_max == 632:
        assert p.log_v[-1] < -9.9e4


def test_symmetric_ten_thousand_layers_against_mpmath():
    lam, lam_star, n_max = 200.0, 1.0, 9999
    n = np.arange(n_max + 1)
    p = couette.profile(n, lam=lam, lam_star=lam_star, fidelity="symmetric")
    ref = to_float(symmetric_log_v(n_max, lam, lam_star, extra=200))
    assert rel_err_log(p.log_v, ref) < 1e-10
    assert float(p.truncation_error) < 1e-12


def test_symmetric_stationary_wall_against_mpmath():
    lam, lam_star, wall = 3.0, 2.0, 9
    n = np.arange(12)
    p = couette.profile(n, lam=lam, lam_star=lam_star, fidelity="symmetric", wall_at=wall)
    ref = to_float(symmetric_log_v(wall - 1, lam, lam_star, wall_at=wall))
    assert rel_err_log(p.log_v[:wall], ref) < 1e-12
    assert np.all(np.isneginf(p.log_v[wall:]))


def test_symmetric_gap_from_one_sided_is_s2_exp():
    """physics.md §1.2: r_n^sym / c_n - 1 ~ c_n c_{n+1} = s^2 exp(-(2n+1)/lam) for small s."""
    lam, lam_star = 2.0, 0.1  # s = e^-10
    n = np.arange(8)
    lv = np.asarray(couette.profile(n, lam=lam, lam_star=lam_star, fidelity="symmetric").log_v)
    k = n[1:6]
    log_c = -1.0 / lam_star - k / lam
    gap = np.expm1(lv[k] - lv[k - 1] - log_c)
    predicted = np.exp(-2.0 / lam_star - (2 * k + 1) / lam)
    np.testing.assert_allclose(gap, predicted, rtol=1e-3)


def test_symmetric_differs_twenty_percent_at_paper_strong_coupling():
    """physics.md: at lam = 2, lam_star = 4.5 the Gaussian is ~20 % off in v_1."""
    n = np.arange(3)
    sym = couette.profile(n, lam=2.0, lam_star=4.5, fidelity="symmetric").log_v
    one = couette.profile(n, lam=2.0, lam_star=4.5).log_v
    assert 0.15 < np.expm1(sym[1] - one[1]) < 0.25


# --------------------------------------------------------------------------- coupled


def coupled_residuals(log_v, phi, lam, lam_star, n_check):
    """Relative residuals of (vcouette1) and of J_{n,n+1} = 0, evaluated in mpmath."""
    v = [mp.exp(mp.mpf(float(x))) for x in log_v]
    ph = [mp.mpf(float(x)) for x in phi]
    s = mp.exp(-mp.mpf(1) / lam_star)
    E = mp.exp(mp.mpf(1) / lam)
    res_v, res_j = [], []
    for k in range(1, n_check):
        res_v.append(abs(v[k] - s * ph[k] * (v[k - 1] + v[k + 1])) / v[k])
    for k in range(0, n_check - 2):
        vm1 = v[0] if k == 0 else v[k - 1]  # v_{-1} = v_0
        # J / sigma_+ = v_{n-1}(phi_n - E phi_{n+1}) + v_{n+2}(E phi_n - phi_{n+1})
        J = vm1 * (ph[k] - E * ph[k + 1]) + v[k + 2] * (E * ph[k] - ph[k + 1])
        scale = vm1 * (ph[k] + E * ph[k + 1]) + v[k + 2] * (E * ph[k] + ph[k + 1])
        res_j.append(abs(J) / scale)
    return float(max(res_v)), float(max(res_j))


@pytest.mark.parametrize("lam, lam_star", [(2.0, 0.4), (2.0, 1.0), (2.0, 2.5), (2.0, 3.5), (20.0, 1.2), (0.5, 3.0)])
def test_coupled_satisfies_discrete_equations(lam, lam_star):
    n = np.arange(40)
    p = couette.profile(n, lam=lam, lam_star=lam_star, fidelity="coupled")
    assert bool(p.exists) and int(p.status) == 0
    assert np.all(np.isfinite(p.log_v)) and np.all(p.phi > 0)
    assert np.all(np.diff(p.log_v) < 0)  # positive and decaying
    rv, rj = coupled_residuals(p.log_v, p.phi, lam, lam_star, 30)
    assert rv < 1e-10 and rj < 1e-10
    assert float(p.phi[0]) == 1.0


def test_coupled_reduces_to_symmetric_under_weak_coupling():
    n = np.arange(30)
    for lam, lam_star in [(2.0, 0.2), (5.0, 0.3), (0.5, 0.5)]:
        c = couette.profile(n, lam=lam, lam_star=lam_star, fidelity="coupled")
        s = couette.profile(n, lam=lam, lam_star=lam_star, fidelity="symmetric")
        # the v_{n+2} term is O(v_{n+2}/v_{n-1}) = O(r^3) relative, except at the wall where
        # v_{-1} = v_0 makes it t_0 = v_2/v_0 = r_1 r_2 ~ s^2 = exp(-2/lam_star)
        bound = 10 * np.exp(-2.0 / lam_star)
        assert rel_err_log(c.log_v, s.log_v) < bound
        np.testing.assert_allclose(c.phi, s.phi, rtol=bound)


def test_coupled_differs_under_strong_coupling():
    n = np.arange(10)
    c = couette.profile(n, lam=2.0, lam_star=3.5, fidelity="coupled")
    s = couette.profile(n, lam=2.0, lam_star=3.5, fidelity="symmetric")
    assert np.expm1(c.log_v[2] - s.log_v[2]) > 0.3  # tens of percent
    assert abs(c.phi[3] / s.phi[3] - 1) > 0.1


def test_coupled_stationary_wall_boundary_conditions():
    n = np.arange(12)
    wall = 8
    p = couette.profile(n, lam=2.0, lam_star=2.0, fidelity="coupled", wall_at=wall)
    assert np.all(np.isneginf(p.log_v[wall:]))  # v_N = v_{N+1} = 0
    lv = np.asarray(p.log_v[:wall])
    padded = np.concatenate([lv, [-np.inf, -np.inf]])
    rv, rj = coupled_residuals(padded, np.concatenate([p.phi[:wall], [1.0, 1.0]]), 2.0, 2.0, wall)
    assert rv < 1e-10 and rj < 1e-10


# --------------------------------------------------------------------------- no solution


@pytest.mark.parametrize(
    "fidelity, lam, lam_star, needle",
    [
        ("symmetric", 200.0, 200.0, "1 - c_n r_{n+1} <= 0"),
        ("symmetric", 20.0, 2.3, "1 - c_n r_{n+1} <= 0"),
        ("coupled", 2.0, 4.5, "Newton"),
        ("coupled", 200.0, 200.0, "lam_star = 200"),
    ],
)
def test_no_solution_raises_typed_error(fidelity, lam, lam_star, needle):
    with pytest.raises(granjax.NoSolutionError) as info:
        couette.profile(np.arange(40), lam=lam, lam_star=lam_star, fidelity=fidelity)
    assert needle in str(info.value)
    assert f"lam = {lam}" in str(info.value)


def test_bad_arguments_raise_parameter_error():
    with pytest.raises(granjax.ParameterError, match="fidelity"):
        couette.profile(np.arange(3), lam=1.0, lam_star=1.0, fidelity="exact")
    with pytest.raises(granjax.ParameterError, match="lam"):
        couette.profile(np.arange(3), lam=-1.0, lam_star=1.0)
    with pytest.raises(granjax.ParameterError, match=">= 0"):
        couette.profile(np.array([-1, 0]), lam=1.0, lam_star=1.0)


# --------------------------------------------------------------------------- hard cases

HARD = [0.02, 0.3, 2.0, 30.0, 200.0]


@pytest.mark.parametrize("fidelity", couette.FIDELITIES)
@pytest.mark.slow
def test_hard_case_grid_never_silent(fidelity):
    """lam, lam_star across [0.02, 200], N = 10,000: a finite profile or a typed error/flag."""
    import jax

    n = np.arange(10_000)
    flagged = jax.jit(
        lambda lam, ls: couette.profile(n, lam=lam, lam_star=ls, fidelity=fidelity)
    )
    for lam in HARD:
        for lam_star in HARD:
            out = flagged(lam, lam_star)
            assert np.all(np.isfinite(out.log_v)), (lam, lam_star)
            assert np.all(np.isfinite(out.phi)) and np.all(out.phi >= 0)  # exp(-n/lam) may underflow
            try:
                eager = couette.profile(n, lam=lam, lam_star=lam_star, fidelity=fidelity)
            except granjax.NoSolutionError:
                assert not bool(out.exists) and int(out.status) != 0
                continue
            assert bool(out.exists) and int(out.status) == 0
            assert bool(eager.monotone) == bool(np.all(np.diff(eager.log_v) < 0)), (lam, lam_star)
            np.testing.assert_array_equal(eager.log_v, out.log_v)


def test_density():
    phi = np.exp(-np.arange(5) / 2.0)
    np.testing.assert_allclose(couette.density(phi, rho_cp=0.64, a=0.3), 0.64 * (1 - 0.3 * phi))


@pytest.mark.parametrize("lam", [0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 1000.0])
@pytest.mark.parametrize("lam_star", [0.2, 0.5, 1.0, 1.4, 2.0, 5.0])
@pytest.mark.slow
def test_symmetric_adaptive_tail_equals_full_tail(lam, lam_star):
    """The symmetric model stops its tail early only where a bound (every c_n < 1/2) proves the
    deeper layers cannot matter: the ratios then equal those with the full 128-layer tail to
    rounding, and the two closures agree. Where some c_n >= 1/2 the full tail is used."""
    from granjax.couette import _symmetric_pass, _tail_length

    log_s, inv_lam = np.float64(-1.0 / lam_star), np.float64(1.0 / lam)
    weak = np.exp(log_s - inv_lam) < 0.5  # c_1 < 1/2
    cap = 128  # the old fixed tail depth
    for k in (1, 10, 39):
        t = int(_tail_length(log_s, inv_lam, k, cap))
        short = _symmetric_pass(log_s, inv_lam, k, False, np.int32(t))
        full = _symmetric_pass(log_s, inv_lam, k, False, np.int32(cap))
        if not weak:
            assert t == cap
            continue
        # the tail never exceeds the cap and never drops to zero layers, since the fixed-point
        # closure needs one layer to act through
        assert t >= 1, f"tail of {t} layers"
        assert t <= cap, f"tail of {t} layers above the cap {cap}"
        x_short, x_full = np.asarray(short[0]), np.asarray(full[0])
        eps = np.finfo(float).eps
        assert np.all(np.abs(x_short - x_full) <= 4 * eps * np.maximum(np.abs(x_full), 1.0))
        # the bracket from the short tail is closed to rounding at every requested layer
        assert np.sum(np.abs(x_short[:, 1] - x_short[:, 0])) <= 8 * eps * np.sum(np.abs(x_full))
        # and the tangent coefficients agree too
        for i in (1, 2):
            assert np.allclose(short[i], full[i], rtol=1e-13, atol=1e-13)


def test_symmetric_adaptive_tail_is_short_for_the_benchmark_profile():
    """Not vacuous: the 40-layer benchmark profile (lam = 10, lam_star = 1.5) needs ~10 tail
    layers, not 128, and its profile still matches the mpmath reference."""
    from granjax.couette import _tail_length

    assert int(_tail_length(np.float64(-1 / 1.5), np.float64(0.1), 39, 128)) <= 16
    n = np.arange(40)
    p = couette.profile(n, lam=10.0, lam_star=1.5, fidelity="symmetric")
    ref = to_float(symmetric_log_v(39, 10.0, 1.5))
    assert rel_err_log(p.log_v, ref) < 1e-13
    assert float(p.truncation_error) < 1e-20


@pytest.mark.parametrize("m", [1, 7, 40, 256, 257, 300])  # up to 256 the product, then the scan
@pytest.mark.parametrize("bad", [None, -np.inf, np.inf, np.nan, "both infinities"])
@pytest.mark.slow
def test_log_v_running_sum_is_numpys_cumsum(m, bad):
    """ln v_n = ln v_0 + sum_{k<=n} ln r_k, either way it is computed (one matrix product up to
    _SUM_AS_PRODUCT layers, an associative scan beyond), against NumPy's sequential cumsum: the
    same values to rounding, the same non-finite entries (a -inf ratio is a layer at rest:
    everything behind it is -inf, the layers before it keep their values), and the same tangent
    where the values are finite."""
    import jax

    from granjax.couette import _SUM_AS_PRODUCT, _log_v_from_ratios

    # the path taken: a matrix product up to the threshold, none beyond
    jaxpr = str(jax.make_jaxpr(_log_v_from_ratios)(np.zeros((m, 2)), 0.0))
    assert ("dot_general" in jaxpr) == (m <= _SUM_AS_PRODUCT) and _SUM_AS_PRODUCT == 256
    rng = np.random.default_rng(m)
    x = -np.abs(rng.standard_normal((m, 2)))
    if bad == "both infinities" and m > 2:  # +inf first in one column, -inf first in the other
        x[m // 3, 0], x[m // 2, 0] = np.inf, -np.inf
        x[m // 3, 1], x[m // 2, 1] = -np.inf, np.inf
    elif bad == "both infinities":
        x[0, 0], x[0, 1] = np.inf, -np.inf
    elif bad is not None:
        x[m // 2, 1] = bad
    with np.errstate(invalid="ignore"):
        want = 0.25 + np.concatenate([np.zeros((1, 2)), np.cumsum(x, axis=0)])
    got = np.asarray(jax.jit(_log_v_from_ratios)(x, 0.25))
    assert got.shape == (m + 1, 2)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    assert np.array_equal(np.isposinf(got), np.isposinf(want))
    assert np.array_equal(np.isneginf(got), np.isneginf(want))
    fin = np.isfinite(want)
    scale = np.cumsum(np.abs(np.where(np.isfinite(x), x, 0.0)), axis=0).max() + 1.0
    assert np.all(np.abs(got[fin] - want[fin]) <= 4 * m * np.finfo(float).eps * scale)
    # the tangent: the running sum of the tangents (where the values are finite)
    dx = rng.standard_normal((m, 2))
    _, tangent = jax.jvp(lambda y: _log_v_from_ratios(y, 0.25), (x,), (dx,))
    dwant = np.concatenate([np.zeros((1, 2)), np.cumsum(dx, axis=0)])
    np.testing.assert_allclose(np.asarray(tangent)[fin], dwant[fin], rtol=0, atol=1e-12 * m)


def test_log_v_running_sum_float32_and_vmap():
    """The product path in float32 (a float32 result, within float32 rounding of NumPy's float64
    cumsum) and under vmap over profiles (each member its own running sum)."""
    import jax

    from granjax.couette import _log_v_from_ratios

    x = -np.abs(np.random.default_rng(0).standard_normal((5, 40, 2)))
    want = 0.5 + np.concatenate([np.zeros((5, 1, 2)), np.cumsum(x, axis=1)], axis=1)
    got = jax.vmap(lambda y: _log_v_from_ratios(y, np.float32(0.5)))(x.astype(np.float32))
    assert got.dtype == np.float32 and got.shape == (5, 41, 2)
    scale = np.abs(x).sum(axis=1).max() + 1.0
    assert np.max(np.abs(np.asarray(got, float) - want)) <= 4 * 40 * np.finfo(np.float32).eps * scale
