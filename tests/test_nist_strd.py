"""NIST StRD nonlinear regression: all 27 problems, both starts, unweighted, float64.

Certified values must be reached with LRE >= 6 and certified standard deviations with LRE >= 4
(``absolute_sigma=False``: curve_fit's scaling by the reduced chi-square, as NIST's certified
standard deviations are). Lanczos1 is excepted for the standard deviations: its certified
residual sum of squares (1.4e-25) is below float64 resolution of its data, which caps every
float64 solver near 3 digits on them; the test asserts what is reached (>= 2.5).
The per-problem LRE table is printed (run with ``-s``) and written to pytest's cache dir.
"""

import pathlib

import jax.numpy as jnp
import numpy as np
import pytest

import granjax  # noqa: F401  (x64)
from granjax.fit import Param, least_squares, load_nist

DATA = pathlib.Path(__file__).parent / "data" / "nist_strd"
FILES = sorted(DATA.glob("*.dat"))
_TABLE = {}


def lre(estimate, certified):
    """Log relative error (digits of agreement), clipped to [0, 11]."""
    est, cert = np.asarray(estimate, float), np.asarray(certified, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        digits = -np.log10(np.abs(est - cert) / np.abs(cert))
    return np.clip(np.nan_to_num(digits, nan=0.0, posinf=11.0), 0.0, 11.0)


def _residuals(values, x, y, model, k):
    return y - model(tuple(values[f"b{i + 1}"] for i in range(k)), x)


def test_all_problems_present():
    assert len(FILES) == 27
    assert (DATA / "README.md").exists()


@pytest.fixture(scope="module")
def table(request):
    yield _TABLE
    lines = [f"{'problem':<10} {'start':>5} {'LRE values':>11} {'LRE stderr':>11} {'steps':>6}"]
    lines += [f"{name:<10} {start:>5} {v:>11.2f} {s:>11.2f} {n:>6}"
              for (name, start), (v, s, n) in sorted(_TABLE.items())]
    text = "\n".join(lines)
    print("\n" + text)
    out = request.config.cache.mkdir("nist_lre") / "table.txt"
    out.write_text(text + "\n")


@pytest.mark.parametrize("path", FILES, ids=[f.stem for f in FILES])
@pytest.mark.slow
def test_nist_problem(path, table):
    problem = load_nist(path)
    k = len(problem.certified_values)
    args = (jnp.asarray(problem.x), jnp.asarray(problem.y), problem.model, k)
    for start in (1, 2):
        params = {f"b{i + 1}": Param(problem.starts[start - 1][i]) for i in range(k)}
        fit = least_squares(_residuals, params, args=args, absolute_sigma=False, max_steps=3000)
        values = [fit.values[f"b{i + 1}"] for i in range(k)]
        stderr = [fit.stderr[f"b{i + 1}"] for i in range(k)]
        lre_values = lre(values, problem.certified_values).min()
        lre_stderr = lre(stderr, problem.certified_stderr).min()
        table[(problem.name, start)] = (lre_values, lre_stderr, int(fit.n_steps))
        assert fit.dof == len(problem.y) - k  # (Rat43's header says 9: a known NIST typo)
        assert lre_values >= 6, (problem.name, start, lre_values)
        assert lre(fit.chi2, problem.certified_rss) >= (2.5 if problem.name == "Lanczos1" else 6)
        if problem.name == "Lanczos1":
            assert lre_stderr >= 2.5, (problem.name, start, lre_stderr)
        else:
            assert lre_stderr >= 4, (problem.name, start, lre_stderr)
