"""Thin adapter from scenes to the fit engine ``granjax.fit`` (one fit, or a vmapped batch)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import FitError, ParameterError

__all__ = ["ParamSpec", "FitOut", "run_fit", "run_batch", "check_params"]


@dataclasses.dataclass
class ParamSpec:
    value: float
    min: float | None = None
    max: float | None = None
    vary: bool = True
    unit: str = ""
    doc: str = ""


@dataclasses.dataclass
class FitOut:
    names: list[str]
    free: list[str]
    values: dict
    stderr: dict
    stderr_reason: dict
    covariance: np.ndarray
    chi2: float
    dof: int
    ndata: int
    redchi: float
    aic: float
    bic: float
    converged: bool
    message: str
    n_steps: int
    absolute_sigma: bool
    raw: object = None

    @property
    def correlation(self) -> dict:
        sd = np.sqrt(np.diag(self.covariance))
        with np.errstate(invalid="ignore", divide="ignore"):
            c = self.covariance / np.outer(sd, sd)
        return {a: {b: float(c[i, j]) if np.isfinite(c[i, j]) else None
                    for j, b in enumerate(self.free)} for i, a in enumerate(self.free)}

    def derive(self, fn):
        """(value, stderr) of fn(values) by the delta method."""
        if self.raw is None:
            return float(fn(self.values)), math.nan
        v, e = self.raw.derive(lambda vals: fn(vals))
        return float(v), float(e)


def check_params(specs: dict[str, ParamSpec], label: str, probs, *, n_points=None,
                 points_of="") -> None:
    """Bounds and start values of every parameter; with ``n_points``, enough data for the free
    ones (``points_of`` names the tables counted, e.g. " (flow, h_stop, h_start)")."""
    if n_points is not None:
        n_free = sum(s.vary for s in specs.values())
        if n_points <= n_free:
            probs.add(f"{n_points} data points{points_of} for {n_free} free parameters: at least "
                      f"{n_free + 1} are needed")
    for name, p in specs.items():
        lo = -math.inf if p.min is None else p.min
        hi = math.inf if p.max is None else p.max
        if not lo < hi:
            probs.add(f"key parameters.{name}: min = {lo:g} must be below max = {hi:g}")
        elif not (lo <= p.value <= hi):
            probs.add(f"key parameters.{name}: value {p.value:g} is outside its bounds "
                      f"[{lo:g}, {hi:g}]")
        elif not math.isfinite(p.value):
            probs.add(f"key parameters.{name}: value must be finite")


def _params(specs):
    from ..fit import Param

    return {k: Param(float(s.value), min=s.min, max=s.max, vary=bool(s.vary)) for k, s in specs.items()}


def _out(res, absolute_sigma) -> FitOut:
    g = lambda x: float(np.asarray(x))  # noqa: E731
    stderr = {k: g(v) for k, v in res.stderr.items()}
    return FitOut(
        names=list(res.names), free=list(res.param_names),
        values={k: g(v) for k, v in res.values.items()}, stderr=stderr,
        stderr_reason=dict(res.stderr_reason), covariance=np.asarray(res.covariance, float),
        chi2=g(res.chi2), dof=int(np.asarray(res.dof)), ndata=int(np.asarray(res.ndata)),
        redchi=g(res.redchi), aic=g(res.aic), bic=g(res.bic),
        converged=bool(np.asarray(res.converged)), message=str(res.message),
        n_steps=int(np.asarray(res.n_steps)), absolute_sigma=absolute_sigma, raw=res)


def run_fit(residuals, specs: dict[str, ParamSpec], args, *, absolute_sigma=True, loss="linear",
            max_steps=None) -> FitOut:
    from ..fit import least_squares

    if not any(s.vary for s in specs.values()):
        raise FitError("every parameter is fixed (vary = false): nothing to fit; use "
                       "`granjax simulate` to evaluate the model")
    try:
        res = least_squares(residuals, _params(specs), args=tuple(args), method="lm", loss=loss,
                            absolute_sigma=absolute_sigma, max_steps=max_steps)
    except ParameterError as exc:
        raise FitError(str(exc)) from None
    return _out(res, absolute_sigma)


def run_batch(residuals, specs_list: list[dict[str, ParamSpec]], args_list: list[tuple], *,
              absolute_sigma=True, loss="linear", max_steps=None, progress=None, chunk=8,
              desc="profiles") -> list[FitOut]:
    """Fit many same-shaped problems with one compiled, vmapped call per chunk (tqdm bar)."""
    from ..fit import least_squares

    n = len(args_list)
    if n == 0:
        return []
    names = list(specs_list[0])
    chunk = max(1, min(chunk, n))
    n_chunks = -(-n // chunk)
    total = n_chunks * chunk
    pad = lambda lst: lst + [lst[0]] * (total - len(lst))  # noqa: E731
    specs_list = pad(list(specs_list))
    args_list = pad(list(args_list))
    template = {k: s for k, s in specs_list[0].items()}

    def one(start, args):
        from ..fit import Param

        params = {k: Param(start[k], min=template[k].min, max=template[k].max,
                           vary=template[k].vary) for k in names}
        return least_squares(residuals, params, args=args, method="lm", loss=loss,
                             absolute_sigma=absolute_sigma, max_steps=max_steps)

    batched = jax.vmap(one)
    outs = []
    bar = None
    if progress is None or progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, desc=f"fitting {desc}", unit="profile", leave=False,
                   disable=progress is None and None)
    try:
        for c in range(n_chunks):
            sl = slice(c * chunk, (c + 1) * chunk)
            starts = {k: jnp.asarray([s[k].value for s in specs_list[sl]], float) for k in names}
            args = jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]),
                                          *args_list[sl])
            res = batched(starts, tuple(args))
            for i in range(chunk):
                if c * chunk + i >= n:
                    break
                member = jax.tree_util.tree_map(lambda a, i=i: a[i], res)
                outs.append(_out(member, absolute_sigma))
            if bar is not None:
                bar.update(min(chunk, n - c * chunk))
    finally:
        if bar is not None:
            bar.close()
    return outs
