"""``FitResult``: the immutable outcome of a fit (a pytree; batched under ``vmap``)."""

from __future__ import annotations

import dataclasses
import html
import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["FitResult"]

from .._status import reason_text
from .._status import SOLVER_MESSAGES as _MESSAGES
from .._status import STATUS_MAX_STEPS, steps_text
from ._stats import aic_convention


def _elementwise(fn, array):
    """``fn`` on each element of a concrete array: a scalar result, or a nested list."""
    a = np.asarray(array)
    return fn(a.item()) if a.ndim == 0 else [_elementwise(fn, x) for x in a]


def _plain(x):
    """JSON-ready: floats (NaN/inf -> None), ints, bools, nested lists."""
    a = np.asarray(x)
    if a.dtype == bool:
        return a.tolist()
    if np.issubdtype(a.dtype, np.integer):
        return a.tolist()
    return _elementwise(lambda v: float(v) if math.isfinite(v) else None, a.astype(float))


def _fmt(v) -> str:
    return "nan" if not np.isfinite(v) else f"{v:.8g}"


def _static(**kw):
    """A field that is part of the pytree's structure, not a leaf (``register_dataclass``)."""
    return dataclasses.field(metadata={"static": True}, **kw)


# A frozen dataclass registered as a pytree, as equinox.Module would make it: JAX's own
# registration, so that the fit engine needs no import of equinox in every process that traces
# a fit (a cold ``granjax fit``, a notebook's ``import granjax.fit``; benchmarks/DESIGN.md, "Imports").
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class FitResult:
    """Best-fit values with error bars and fit statistics. Immutable; a pytree.

    ``values``/``stderr`` hold every parameter (fixed ones with stderr NaN); ``covariance`` and
    ``correlation`` are over the varying parameters in ``param_names`` order. Under ``vmap``
    every array gains the batch axes in front.
    """

    values: dict
    stderr: dict
    covariance: jax.Array
    chi2: jax.Array
    dof: jax.Array
    ndata: jax.Array
    converged: jax.Array
    n_steps: jax.Array
    residual: jax.Array
    cond: jax.Array
    status: jax.Array
    reason_codes: jax.Array
    param_names: tuple = _static()
    names: tuple = _static()
    bounds: tuple = _static(default=())  # (min, max) per name, None if absent
    method: str = _static(default="lm")
    loss: str = _static(default="linear")
    absolute_sigma: bool = _static(default=True)

    # ---- statistics -------------------------------------------------------------------------
    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(jnp.shape(self.chi2))

    @property
    def nfree(self) -> int:
        return len(self.param_names)

    @property
    def redchi(self):
        return jnp.where(self.dof > 0, self.chi2 / jnp.maximum(self.dof, 1), jnp.nan)

    @property
    def m2loglike(self):
        """``-2 ln L`` of the Gaussian likelihood without its normalisation constant: ``chi2``
        with known error bars (``absolute_sigma``), ``n ln(chi2/n)`` where their scale is
        estimated (profiled out). granjax's one convention (:mod:`granjax.fit._stats`)."""
        if self.absolute_sigma:
            return self.chi2
        return self.ndata * jnp.log(self.chi2 / self.ndata)

    @property
    def aic(self):
        """Akaike information criterion ``-2 ln L + 2 k`` (:attr:`m2loglike`; the same as
        ``fit_scene``'s; lmfit's ``n ln(chi2/n) + 2 k`` where the error scale is estimated)."""
        return self.m2loglike + 2 * self.nfree

    @property
    def bic(self):
        """Bayesian information criterion ``-2 ln L + k ln n`` (:attr:`m2loglike`)."""
        return self.m2loglike + jnp.log(self.ndata) * self.nfree

    @property
    def gof_p_value(self):
        """``P(chi2_dof >= chi2)``, the goodness of fit where the error bars are known; NaN where
        their scale is estimated (chi2/dof is then 1 by construction)."""
        from ._stats import tail_probabilities

        if not self.absolute_sigma:
            return np.full(np.shape(self.chi2), math.nan)[()]
        chi2, dof = np.asarray(self.chi2, float), np.asarray(self.dof)
        return np.vectorize(lambda c, d: tail_probabilities(float(c), int(d))[0], otypes=[float])(chi2, dof)[()]

    def interval(self, level: float = 0.95) -> dict:
        """Per parameter ``(lower, upper)`` of the ``level`` confidence interval
        ``value +- q stderr``: ``q`` the normal quantile with known error bars, Student's t with
        the fit's ``dof`` where the error scale is estimated (``absolute_sigma=False``). NaN
        where there is no error bar."""
        from ._stats import quantile

        self._single("interval()")
        q = quantile(level, None if self.absolute_sigma else int(self.dof))
        out = {}
        for n in self.names:
            v, s = float(self.values[n]), float(self.stderr[n])
            out[n] = (v - q * s, v + q * s)
        return out

    @property
    def correlation(self):
        sd = jnp.sqrt(jnp.diagonal(self.covariance, axis1=-2, axis2=-1))
        return self.covariance / (sd[..., :, None] * sd[..., None, :])

    @property
    def message(self):
        """Why the fit did (not) converge: a str, or nested lists of str for a batch."""
        return _elementwise(_MESSAGES.__getitem__, self.status)

    @property
    def stderr_reason(self) -> dict:
        """Per parameter, why its error bar is missing or unreliable ("" where it is fine)."""
        codes = np.asarray(self.reason_codes)
        return {n: _elementwise(reason_text, codes[..., i]) for i, n in enumerate(self.names)}

    # ---- derived quantities -----------------------------------------------------------------
    def derive(self, fn):
        """``(value, stderr)`` of ``fn(values)`` by the delta method (``jax.grad``).

        Parameters held at a bound enter as constants; for a batch both are arrays.
        """
        free = self.param_names

        def one(values, cov):
            def f(x):
                return fn({**values, **dict(zip(free, x))})

            x = jnp.stack([values[n] for n in free])
            held = jnp.isnan(jnp.diagonal(cov)) & ~jnp.all(jnp.isnan(cov))
            cov = jnp.where(held[:, None] | held[None, :], 0.0, cov)
            value, grad = jax.value_and_grad(f)(x)
            return value, jnp.sqrt(grad @ cov @ grad)

        for _ in self.batch_shape:
            one = jax.vmap(one)
        return one(self.values, self.covariance)

    # ---- presentation -----------------------------------------------------------------------
    def _single(self, what: str) -> None:
        if self.batch_shape:
            raise ValueError(f"{what} of a batched FitResult: index one member first, "
                             "e.g. jax.tree_util.tree_map(lambda a: a[0], result)")

    def to_dict(self) -> dict:
        """JSON-ready dict of plain floats, lists and str (NaN -> None); batches give lists."""
        return {
            "method": self.method,
            "loss": self.loss,
            "absolute_sigma": self.absolute_sigma,
            "param_names": list(self.param_names),
            "values": {n: _plain(v) for n, v in self.values.items()},
            "stderr": {n: _plain(v) for n, v in self.stderr.items()},
            "stderr_reason": self.stderr_reason,
            "covariance": _plain(self.covariance),
            "correlation": _plain(self.correlation),
            "chi2": _plain(self.chi2),
            "dof": _plain(self.dof),
            "ndata": _plain(self.ndata),
            "redchi": _plain(self.redchi),
            "aic": _plain(self.aic),
            "bic": _plain(self.bic),
            "gof_p_value": _plain(self.gof_p_value),
            "converged": _plain(self.converged),
            "message": self.message,
            "n_steps": _plain(self.n_steps),
            "condition_number": _plain(self.cond),
        }

    def _rows(self):
        reasons = self.stderr_reason
        for n in self.names:
            v, s = float(self.values[n]), float(self.stderr[n])
            rel = f"({100 * abs(s / v):.2f}%)" if np.isfinite(s) and v != 0 else ""
            yield n, _fmt(v), _fmt(s), rel, reasons[n]

    def _stats(self):
        return [
            ("fitting method", f"{self.method} (loss {self.loss})"),
            ("converged", f"{bool(self.converged)} ({self.message})"),
            ("steps", steps_text(self.n_steps, self.method == "lm" and int(self.status) == STATUS_MAX_STEPS)),
            ("data points", str(int(self.ndata))),
            ("variables", str(self.nfree)),
            ("chi-square", _fmt(float(self.chi2))),
            ("reduced chi-square", _fmt(float(self.redchi))),
            ("Akaike info crit", _fmt(float(self.aic))),
            ("Bayesian info crit", _fmt(float(self.bic))),
            ("AIC/BIC convention", aic_convention(bool(self.absolute_sigma))),
            ("error bars", "absolute sigma" if self.absolute_sigma else "scaled by reduced chi2"),
            ("goodness of fit", self._gof_text()),
            ("95% intervals", self._interval_text()),
        ]

    def _gof_text(self) -> str:
        from ._stats import goodness_of_fit

        return goodness_of_fit(float(self.chi2), int(self.dof), absolute_sigma=self.absolute_sigma)[1]

    def _interval_text(self) -> str:
        from ._stats import interval_rule

        return "value +- q stderr, " + interval_rule(self.absolute_sigma, int(self.dof))

    def _correlations(self, threshold=0.1):
        corr = np.asarray(self.correlation)
        pairs = [(abs(corr[i, j]), self.param_names[i], self.param_names[j], corr[i, j])
                 for i in range(self.nfree) for j in range(i + 1, self.nfree)
                 if np.isfinite(corr[i, j]) and abs(corr[i, j]) >= threshold]
        return [(a, b, c) for _, a, b, c in sorted(pairs, reverse=True)]

    def report(self) -> str:
        """lmfit-like plain-text report."""
        self._single("report()")
        lines = ["[[Fit Statistics]]"]
        lines += [f"    {k + ':':<22}{v}" for k, v in self._stats()]
        lines.append("[[Variables]]")
        for n, v, s, rel, why in self._rows():
            note = f" ({why})" if why else ""
            lines.append(f"    {n + ':':<14}{v:>16} +/- {s:<14}{rel}{note}")
        corr = self._correlations()
        if corr:
            lines.append("[[Correlations]] (unreported correlations are < 0.100)")
            lines += [f"    C({a}, {b}){'':<4}= {c:+.4f}" for a, b, c in corr]
        return "\n".join(lines)

    def _repr_html_(self) -> str:
        self._single("_repr_html_()")
        esc = html.escape
        stats = "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in self._stats())
        rows = "".join(
            "<tr>" + "".join(f"<td>{esc(c)}</td>" for c in row) + "</tr>" for row in self._rows()
        )
        head = "".join(f"<th>{h}</th>" for h in ("name", "value", "stderr", "relative", "note"))
        return (f"<h4>Fit Statistics</h4><table>{stats}</table>"
                f"<h4>Variables</h4><table><tr>{head}</tr>{rows}</table>")

    def __repr__(self) -> str:
        if self.batch_shape:
            return f"FitResult(batch_shape={self.batch_shape}, params={list(self.names)})"
        return self.report()
