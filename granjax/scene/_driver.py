"""The one fit driver for every scene kind: padding, error scales, multistart, batches.

A :class:`Problem` is one data set of a scene kind: its static model configuration (hashable),
its data blocks, its parameters, its multistart grid, the grids of its curves and, for incline
flow tables, the cutoff constraints. The driver

1. pads every block to a bucket size (masked rows), so that one compiled program serves every
   table of the kind with that bucket;
2. fits every start with ``granjax.fit.least_squares`` (one compiled program for a single data
   set, called once per start: on a CPU that is as fast as a vmapped multistart and compiles in
   half the time), or a whole batch of (data set, start) members with ``jax.vmap`` of
   ``least_squares`` in chunks of a fixed size (one compiled program per chunk size);
3. estimates the common scale of every block whose errors came from the error rule (maximum
   likelihood with one variance per such table: the fit is repeated with the scales updated
   until they settle; a single table needs no repeat, the scale only rescales the covariance);
4. evaluates, in one more compiled program, the model at the data, its curves with their
   1-sigma bands, the derived quantities and the observables, each with its delta-method error;
5. returns an :class:`Outcome`: values, errors, covariance, the statistics and an honest status
   (``converged``, ``at_bound``, ``not_converged``, ``no_solution``).

Every compiled program goes through :class:`granjax._cache.Program`, so a later process loads
it from disk instead of tracing and compiling again.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .._cache import Program
from .._status import AT_BOUND as _AT_BOUND
from .._status import SOLVER_MESSAGES as _MESSAGES
from .._status import Status, of_fit, reason_text
from .._threads import calls, workers
from ._spec import bucket

__all__ = ["Problem", "Outcome", "fit_one", "fit_many", "prefetch", "evaluate", "STATUSES", "FitOptions"]

STATUSES = tuple(s.value for s in Status if s is not Status.SIMULATED)
NONFINITE = 1.0e6  # residual of a point where the model is not finite (e.g. h_stop = 0)
NO_SOLUTION = math.nan  # residuals where the model has no solution: such a point is never accepted
SMALL_CHUNK, CHUNK = 16, 512
_MAX_SCALE_ROUNDS = 12


@dataclasses.dataclass(frozen=True)
class FitOptions:
    loss: str = "linear"
    max_steps: int | None = None


@dataclasses.dataclass(frozen=True)
class Problem:
    label: str
    model: object
    blocks: tuple
    specs: dict
    starts: tuple
    grid: dict
    constraints: dict | None = None
    pid: str | None = None

    @property
    def names(self) -> tuple:
        return tuple(self.specs)

    @property
    def free(self) -> tuple:
        return tuple(k for k, s in self.specs.items() if s.vary)


@dataclasses.dataclass(frozen=True)
class Quantities:
    """A fit's post-fit quantities (the post program's output at the best start), each a
    ``(value, error)`` pair of arrays, the error by the delta method, grouped as the model
    reports them: its ``quantities`` return one flat mapping of ``"<group>/<name>"`` keys (inside
    the compiled program, where plain containers are what a serialised executable keeps), which
    :meth:`from_flat` sorts into these fields once, on the host.

    ``pred``: the model at each table's rows (by table); ``curve``: model curves on the scene's
    grid; ``obs``: observables; ``derived``: derived parameters; ``profile``, ``angle``: one
    value per profile or per angle (incline); ``constraint``: the cutoff constraints' values."""

    pred: dict = dataclasses.field(default_factory=dict)
    curve: dict = dataclasses.field(default_factory=dict)
    obs: dict = dataclasses.field(default_factory=dict)
    derived: dict = dataclasses.field(default_factory=dict)
    profile: dict = dataclasses.field(default_factory=dict)
    angle: dict = dataclasses.field(default_factory=dict)
    constraint: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def from_flat(cls, flat: dict) -> "Quantities":
        groups = {f.name: {} for f in dataclasses.fields(cls)}
        for key in sorted(flat):
            group, _, name = key.partition("/")
            if group not in groups or not name:
                raise ValueError(f"a model quantity is named {key!r}: its name must be one of "
                                 f"{', '.join(g + '/<name>' for g in groups)}")
            groups[group][name] = flat[key]
        return cls(**groups)

    def map(self, fn) -> "Quantities":
        """Every ``(value, error)`` pair through ``fn(value, error)``."""
        return Quantities(**{f.name: {k: fn(*vs) for k, vs in getattr(self, f.name).items()}
                             for f in dataclasses.fields(self)})


@dataclasses.dataclass
class Outcome:
    problem: Problem
    values: dict
    stderr: dict
    reasons: dict
    free: tuple
    covariance: np.ndarray
    engine_converged: bool
    status: str
    message: str
    n_steps: int
    sigma: dict
    scales: dict
    chi2_blocks: dict
    chi2: float
    n_points: int
    n_free: int
    m2loglike: float
    quantities: Quantities
    exists: bool
    #: chi2 with the errors before their estimated scale (``chi2`` where none is estimated)
    chi2_raw: float = math.nan

    @property
    def dof(self) -> int:
        return self.n_points - self.n_free

    @property
    def redchi(self) -> float:
        return self.chi2 / self.dof if self.dof > 0 else math.nan

    @property
    def aic(self) -> float:
        return self.m2loglike + 2 * self.n_free

    @property
    def bic(self) -> float:
        return self.m2loglike + math.log(max(self.n_points, 1)) * self.n_free

    @property
    def converged(self) -> bool:
        return self.status in ("converged", "at_bound")

    @property
    def absolute_sigma(self) -> bool:
        return not any(b.estimated for b in self.problem.blocks)

    def pred(self, table) -> np.ndarray:
        return self.quantities.pred[table][0]

    def residuals(self, table) -> np.ndarray:
        b = next(b for b in self.problem.blocks if b.table == table)
        return (b.y - self.pred(table)) / self.sigma[table]


# --------------------------------------------------------------------------------------------
# padded data and the residual function


def _pad(a: np.ndarray, size: int) -> np.ndarray:
    a = np.asarray(a)
    if len(a) == size:
        return a
    fill = a[-1:] if len(a) else np.zeros(1, a.dtype)
    return np.concatenate([a, np.repeat(fill, size - len(a), axis=0)])


def _sizes(problems) -> dict:
    sizes = {}
    for p in problems:
        for b in p.blocks:
            sizes[b.table] = max(sizes.get(b.table, 0), b.n, b.pad_to)
        if p.constraints is not None:
            sizes["_c"] = max(sizes.get("_c", 0), len(p.constraints["h"]), p.constraints.get("pad_to", 0))
    return {k: bucket(v) for k, v in sizes.items()}


def _data(problem: Problem, sizes: dict, sigma: dict | None = None) -> dict:
    """The padded data pytree of one problem (``sigma`` overrides the blocks' errors)."""
    out = {}
    for b in problem.blocks:
        n = sizes[b.table]
        s = b.sigma if sigma is None else sigma[b.table]
        out[b.table] = {"x": {k: _pad(v, n) for k, v in b.x.items()}, "y": _pad(b.y, n).astype(float),
                        "sigma": _pad(s, n).astype(float), "mask": np.arange(n) < b.n}
    if problem.constraints is not None:
        c = problem.constraints
        n = sizes["_c"]
        out["_c"] = {"theta": _pad(c["theta"], n).astype(float), "h": _pad(c["h"], n).astype(float),
                     "flowing": _pad(c["flowing"], n), "mask": np.arange(n) < len(c["h"])}
    return out


@dataclasses.dataclass(frozen=True)
class Residuals:
    """``(y - model)/sigma`` of every block (padded rows zero), then the constraint rows; a
    point where the model is not finite gets the large :data:`NONFINITE` (the others still pull
    the fit back), every point of a model without a solution :data:`NO_SOLUTION` (NaN: the
    solver never accepts a step there, and a start there ends as not converged)."""

    model: object
    tables: tuple

    def __call__(self, values, data):
        import jax.numpy as jnp

        x = {t: data[t]["x"] for t in self.tables}
        preds, exists, penalty = self.model.predict(values, x, data.get("_c"))
        parts = [jnp.where(data[t]["mask"], (data[t]["y"] - preds[t]) / data[t]["sigma"], 0.0)
                 for t in self.tables]
        if penalty is not None:
            parts.append(penalty)
        r = jnp.concatenate(parts)
        r = jnp.where(jnp.isfinite(r), r, NONFINITE)
        return jnp.where(exists, r, NO_SOLUTION)


def _params_meta(problem: Problem) -> tuple:
    return tuple((k, s.min, s.max, s.vary) for k, s in problem.specs.items())


def _fit_fn(problem: Problem, meta, opts: FitOptions, stage: str = "fit"):
    """The fit of one start: one compiled program per scene configuration. What the result
    reports at the best fit (the post quantities with their delta-method errors) is a program of
    its own (:func:`_post_program`), run once per problem at its best start, not at every start;
    a cold process compiles the two at once (XLA releases the GIL), and a warm one loads two
    smaller executables instead of one large one. ``stage``: the whole fit, ``(x0, data, grid)
    -> outputs``, or its halves (:func:`granjax.fit._least_squares.solve_stage`): ``"solve"``,
    ``(x0, data, grid) -> solved``, and ``"finish"``, ``(x0, data, solved, grid) -> outputs``."""
    tables = tuple(b.table for b in problem.blocks)
    residuals = Residuals(problem.model, tables)

    def fit(x0, data, *rest):  # rest: (grid,), or (solved, grid) for the finish
        from ..fit import Param
        from ..fit._least_squares import finish_stage, least_squares, solve_stage

        params = {k: Param(x0[i], min=lo, max=hi, vary=v) for i, (k, lo, hi, v) in enumerate(meta)}
        options = dict(args=(data,), loss=opts.loss, max_steps=opts.max_steps, absolute_sigma=True)
        if stage == "solve":
            return solve_stage(residuals, params, **options)
        r = (finish_stage(residuals, params, rest[0], **options) if stage == "finish"
             else least_squares(residuals, params, **options))
        # plain containers out (a serialised executable keeps its output tree)
        return {"values": r.values, "stderr": r.stderr, "covariance": r.covariance, "chi2": r.chi2,
                "converged": r.converged, "n_steps": r.n_steps, "status": r.status,
                "reason_codes": r.reason_codes}

    return fit, (residuals, meta, opts, stage)


class _Staged:
    """A batched fit as two programs, the solver's run and the finish (final evaluation,
    covariance): ``(x0, data, grid) -> outputs``, as one :class:`Program` would be.

    Why: a warm process loads an executable on one core (XLA parses its HLO), and a batch's
    solver was the one large executable of its process: the 200-profile table of
    ``benchmarks/bench_startup.py`` waited for it. Its two halves load at once on two cores.
    The numbers are those of the one program, bit for bit (tests/test_fit.py, for one fit and
    vmapped; every bundled scene's result.json and CSVs compared, old and new)."""

    def __init__(self, solve: Program, finish: Program, n_free: int):
        self.solve, self.finish, self.n_free = solve, finish, n_free

    def _solved_like(self, x0):
        import jax

        from ..fit._least_squares import solved_like

        return jax.tree.map(lambda a: np.zeros(x0.shape[:1] + a.shape, a.dtype), solved_like(self.n_free, x0.dtype))

    def prefetch(self, x0, data, grid, compile: bool = False) -> None:
        self.solve.prefetch(x0, data, grid, compile=compile)
        self.finish.prefetch(x0, data, self._solved_like(x0), grid, compile=compile)

    def __call__(self, x0, data, grid):
        return self.finish(x0, data, self.solve(x0, data, grid), grid)


def _fit_program(problem: Problem, opts: FitOptions, batched: bool):
    if not batched:
        fn, key = _fit_fn(problem, _params_meta(problem), opts)
        # a single fit runs for milliseconds: its compile is what the user waits for (Program)
        return Program("solve", fn, key, quick_compile=True)
    import jax

    def program(stage, name, axes):
        fn, key = _fit_fn(problem, _params_meta(problem), opts, stage)
        return Program(name, jax.vmap(fn, in_axes=axes), key)

    return _Staged(program("solve", "solve-batch", (0, 0, None)),
                   program("finish", "finish-batch", (0, 0, 0, None)), n_free=len(problem.free))


def _post_fn(model, names, free, tables):
    """Values and delta-method errors of everything ``model.quantities`` reports.

    Every quantity is flattened into one vector first, so that the program holds one Jacobian
    (``jax.jacfwd``, one tangent per free parameter through one solve of the model) and one
    quadratic form, not one per quantity. Parameters held at a bound enter as constants (the
    errors are conditional on them; the result notes it); a singular covariance gives none."""

    def post(x_all, cov, data, grid):
        import jax
        import jax.numpy as jnp

        idx = jnp.asarray([names.index(k) for k in free], dtype=jnp.int32)
        x = {t: data[t]["x"] for t in tables}
        extra = (data["_c"],) if "_c" in data else ()

        def q(xf):  # each value picked, not scattered into x_all (a scatter is several kernels)
            values = {n: xf[free.index(n)] if n in free else x_all[j] for j, n in enumerate(names)}
            return model.quantities(values, x, grid, *extra)

        shapes_tree = jax.eval_shape(q, x_all[idx])
        keys = sorted(k for k in shapes_tree if k != "exists")
        shapes = [shapes_tree[k].shape for k in keys]

        def flat(xf):  # every quantity and the existence flag (last) in one vector
            o = q(xf)
            parts = [jnp.ravel(o[k]).astype(x_all.dtype) for k in keys]
            return jnp.concatenate(parts + [jnp.reshape(o["exists"], (1,)).astype(x_all.dtype)])

        xf = x_all[idx]
        if len(free):  # values and Jacobian from one forward pass (the engine's construction)
            basis = jnp.eye(len(free), dtype=x_all.dtype)
            values, jac = jax.vmap(lambda t: jax.jvp(flat, (xf,), (t,)), out_axes=(None, -1))(basis)
            singular = jnp.all(jnp.isnan(cov))
            c0 = jnp.where(jnp.isnan(cov), 0.0, cov)
            var = jnp.einsum("ij,jk,ik->i", jac, c0, jac)
            sd = jnp.where(singular | (var < 0), jnp.nan, jnp.sqrt(jnp.abs(var)))
        else:
            values = flat(xf)
            sd = jnp.full_like(values, jnp.nan)
        # Out: the flat vectors as they are, and each quantity's shape as an empty array (no
        # data): the host cuts the vectors (:func:`_posted`). Every quantity and error as an
        # output array of its own cost a copy kernel each, and XLA:CPU compiles every kernel on
        # its own (benchmarks/DESIGN.md, "Kernels of the post program").
        layout = {k: jnp.zeros((*shape, 0), x_all.dtype) for k, shape in zip(keys, shapes)}
        return values[:-1], sd[:-1], values[-1] > 0.5, layout

    return post


def _post_program(problem: Problem, batched: bool) -> Program:
    tables = tuple(b.table for b in problem.blocks)
    fn = _post_fn(problem.model, problem.names, problem.free, tables)
    if batched:
        import jax

        fn = jax.vmap(fn, in_axes=(0, 0, 0, None))
    return Program("post-batch" if batched else "post", fn, (problem.model, problem.names, problem.free, tables),
                   quick_compile=not batched)


# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Start:
    """One start's fit of a problem, on the host: the solver's values, errors, covariance (of
    the free parameters), chi2, convergence, steps, error-bar reason codes and solver status;
    after the post program (:func:`_posted`) also its quantities ``q`` (name -> (value, error))
    and whether the model has a solution (``exists``)."""

    values: dict
    stderr: dict
    cov: np.ndarray
    chi2: float
    converged: bool
    steps: int
    codes: dict
    status: int
    free: tuple
    q: Quantities | None = None
    exists: bool | None = None


def _x0(specs: dict) -> np.ndarray:
    return np.array([s.value for s in specs.values()], dtype=float)


def _host(res, problem) -> Start:
    """One member of a fit program's output as a :class:`Start` (numpy)."""
    names = problem.names
    return Start(values={k: float(np.asarray(res["values"][k])) for k in names},
                 stderr={k: float(np.asarray(res["stderr"][k])) for k in names},
                 cov=np.asarray(res["covariance"], float), chi2=float(np.asarray(res["chi2"])),
                 converged=bool(np.asarray(res["converged"])), steps=int(np.asarray(res["n_steps"])),
                 codes={n: int(c) for n, c in zip(names, np.asarray(res["reason_codes"]))},
                 status=int(np.asarray(res["status"])), free=problem.free)


def _member(res, i) -> dict:
    """Member ``i`` of a batched output that is already on the host (numpy)."""
    import jax

    return jax.tree_util.tree_map(lambda a: a[i], res)


def _better(a: Start, b: Start | None) -> bool:
    """Whether start ``a`` replaces ``b``: the fit engine's rule (:func:`granjax.fit.better_start`)."""
    from ..fit import better_start

    return better_start(a.chi2, a.converged, *(() if b is None else (b.chi2, b.converged)))


def _preds(problem, best) -> dict:
    return {b.table: np.asarray(best.q.pred[b.table][0])[:b.n] for b in problem.blocks}


def _chi2_blocks(problem, sigma, preds) -> dict:
    return {b.table: float(np.sum(((b.y - preds[b.table]) / sigma[b.table]) ** 2)) for b in problem.blocks}


def _raw_sigma(problem) -> dict:
    return {b.table: b.sigma for b in problem.blocks}


def _scales_update(problem: Problem, chi2b: dict, n_free: int) -> dict:
    """ML scale of every block with estimated errors: s^2 = chi2_t N / (n_t (N - k))."""
    n_all = sum(b.n for b in problem.blocks)
    dof = max(n_all - n_free, 1)
    return {b.table: math.sqrt(max(chi2b[b.table], 1e-300) * n_all / (b.n * dof))
            for b in problem.blocks if b.estimated}


def _m2loglike(problem: Problem, chi2_raw: dict, chi2_used: dict) -> float:
    """-2 ln L (constants dropped): chi2 of blocks with known errors, n_t ln(chi2_t/n_t) of
    blocks whose error scale is estimated (profiled out), plus 2 sum ln sigma_i of blocks whose
    weights the fit refined (:func:`_refined`): their weights depend on the model, so two
    models of the same data weigh it differently and the term no longer cancels between them."""
    total = 0.0
    for b in problem.blocks:
        if b.estimated:
            total += b.n * math.log(max(chi2_raw[b.table], 1e-300) / b.n)
        else:
            total += chi2_used[b.table]
        if b.rule.refine:
            total += 2.0 * float(np.sum(np.log(b.sigma)))
    return total


#: rounds of the weights' refinement (:func:`_refined`) at most, and when it has settled: no
#: weight moved by more than this, relative (it moves the estimates by ~1e-3 of their errors)
_REFINE_ROUNDS, _REFINE_RTOL = 8, 1e-3


def _refined(problem: Problem, best: Start) -> Problem | None:
    """The problem with the weights of every block that refines them (one profile, an error
    rule with an ``auto`` floor: ``rule.refine``) taken from the fit ``best``; None where
    none moved by more than :data:`_REFINE_RTOL` (or the fit has no finite chi2).

    The rule's first weights, ``sqrt((rel |y|)^2 + floor^2)`` with the floor from the deepest
    quarter's values, are noisy twice: each point's weight follows its own noise, and the floor
    rests on a few points. Refined: ``sqrt((rel |model|)^2 + floor^2)`` with
    ``floor = 1.4826 median |y - model|`` over the points where the floor dominates
    (``rel |model| < floor``, at least the three smallest), repeated with the fit (iteratively
    reweighted least squares) until the weights settle. Why: with the data's weights and a floor
    from a few points the intervals of a fit with an estimated scale cover less than they say
    (docs/validation.md §3)."""
    if not np.isfinite(best.chi2):
        return None
    preds = _preds(problem, best)
    blocks, moved = [], False
    for b in problem.blocks:
        rule = b.rule
        if not rule.refine:
            blocks.append(b)
            continue
        model = np.abs(preds[b.table])
        rel, floor = float(rule.relative), float(rule.floor_value)
        where = np.flatnonzero(rel * model < floor)
        if where.size < 3:
            where = np.argsort(model, kind="stable")[:3]
        new = 1.4826 * float(np.median(np.abs(b.y - preds[b.table])[where]))
        sig = np.hypot(rel * model, new)
        if not (new > 0 and np.all(np.isfinite(sig))):
            blocks.append(b)
            continue
        moved |= not np.allclose(sig, b.sigma, rtol=_REFINE_RTOL, atol=0.0)
        text = rule.rule.split(" | refined")[0]
        blocks.append(dataclasses.replace(b, sigma=sig, rule=dataclasses.replace(
            rule, floor_value=new, floor=float(f"{new:.4g}"),
            rule=f"{text} | refined from the fit: sigma = sqrt(({rel:g} |model|)^2 + floor^2), floor = 1.4826 "
                 f"median|residual| of the {where.size} points where the floor dominates = {new:.4g}")))
    return dataclasses.replace(problem, blocks=tuple(blocks)) if moved else None


def _refine(problem: Problem, best: Start, refit) -> tuple:
    """``(problem, best)`` after the weights' refinement (:func:`_refined`), refitting from the
    last values each round (``refit(sigma, best) -> best``)."""
    for _ in range(_REFINE_ROUNDS):
        new = _refined(problem, best)
        if new is None:
            break
        problem = new
        best = refit(_raw_sigma(problem), best)
    return problem, best


def _finish(problem: Problem, best: Start, sigma: dict, scales: dict) -> Outcome:
    preds = _preds(problem, best)
    q = dataclasses.replace(best.q, pred={**best.q.pred, **{
        b.table: (preds[b.table], np.asarray(best.q.pred[b.table][1])[:b.n]) for b in problem.blocks}})
    chi2_used = _chi2_blocks(problem, sigma, preds)
    chi2_raw = _chi2_blocks(problem, _raw_sigma(problem), preds)
    exists = best.exists
    at_bound = any(c & _AT_BOUND for c in best.codes.values())
    status = of_fit(bool(best.converged), at_bound, bool(exists)).value
    message = {"no_solution": "the model has no solution for these data at the best parameters found",
               "not_converged": _MESSAGES.get(best.status, "not converged"),
               "at_bound": "converged with a parameter at a bound", "converged": "converged"}[status]
    reasons = {k: reason_text(c) for k, c in best.codes.items()}
    return Outcome(problem=problem, values=best.values, stderr=best.stderr, reasons=reasons,
                   free=best.free, covariance=best.cov, engine_converged=best.converged,
                   status=status, message=message, n_steps=best.steps, sigma=sigma, scales=scales,
                   chi2_blocks=chi2_used, chi2=float(sum(chi2_used.values())),
                   n_points=sum(b.n for b in problem.blocks), n_free=len(best.free),
                   m2loglike=_m2loglike(problem, chi2_raw, chi2_used), quantities=q, exists=exists,
                   chi2_raw=float(sum(chi2_raw.values())))


def _scaled(best: Start, factor: float) -> Start:
    """A fit with raw error bars, with every error scaled by the estimated factor."""
    return dataclasses.replace(best, cov=best.cov * factor ** 2,
                               stderr={k: v * factor for k, v in best.stderr.items()},
                               q=best.q.map(lambda v, s: (v, s * factor)))


def _estimate_scales(problem, best, refit):
    """The error scales of the blocks whose errors came from the rule, and the fit that goes
    with them: one block only rescales the errors; several need refits until the scales settle
    (``refit(sigma, best) -> best``). Returns ``(best, sigma, scales)``."""
    sigma = _raw_sigma(problem)
    est = [b for b in problem.blocks if b.estimated]
    if not est:
        return best, sigma, {}
    n_free = len(best.free)
    if len(problem.blocks) == 1:
        b = problem.blocks[0]
        s = _scales_update(problem, _chi2_blocks(problem, sigma, _preds(problem, best)), n_free)[b.table]
        return _scaled(best, s), {b.table: b.sigma * s}, {b.table: s}
    scales = {b.table: 1.0 for b in est}
    for _ in range(_MAX_SCALE_ROUNDS):
        scales, sigma, settled = _scale_round(problem, best, scales)
        if settled:
            break
        best = refit(sigma, best)
    return best, sigma, scales


def _scale_round(problem: Problem, best: Start, scales: dict) -> tuple:
    """One round of the error scales of a problem of several blocks: ``(scales, sigma,
    settled)``, the scales from the fit ``best`` (:func:`_scales_update`), the blocks' errors
    with them, and whether no scale moved by more than 1e-6 from ``scales``."""
    new = _scales_update(problem, _chi2_blocks(problem, _raw_sigma(problem), _preds(problem, best)), len(best.free))
    settled = all(abs(new[k] / scales[k] - 1) < 1e-6 for k in new)
    return new, {b.table: b.sigma * new.get(b.table, 1.0) for b in problem.blocks}, settled


def _post_args(problem: Problem, data: dict) -> tuple:
    """Arguments of the same shapes and dtypes as :func:`_with_post` gives the post program."""
    k = len(problem.free)
    return (*_post_member(problem, dict.fromkeys(problem.names, 0.0), np.zeros((k, k)), data), problem.grid)


def _post_member(problem: Problem, values: dict, cov, data: dict) -> tuple:
    """The post program's arguments (less the grid) at ``values``."""
    return np.array([values[k] for k in problem.names]), cov, data


def _posted(r: Start, out) -> Start:
    """Fit ``r`` with the post program's output: its quantities (cut out of the program's flat
    values and errors, in the order and shapes of its ``layout``) and whether the model has a
    solution."""
    values, sd, exists, layout = out
    values, sd = np.asarray(values), np.asarray(sd)
    q, start = {}, 0
    for k in sorted(layout):
        shape = np.shape(layout[k])[:-1]
        stop = start + math.prod(shape)
        q[k] = (values[start:stop].reshape(shape).copy(), sd[start:stop].reshape(shape).copy())
        start = stop
    return dataclasses.replace(r, q=Quantities.from_flat(q), exists=bool(exists))


def _with_post(post: Program, problem: Problem, r: Start, data: dict) -> Start:
    """Fit ``r`` with the post quantities at its values (one call of the post program)."""
    return _posted(r, post(*_post_member(problem, r.values, r.cov, data), problem.grid))


def fit_one(problem: Problem, opts: FitOptions = FitOptions(), *, starts=None) -> Outcome:
    """Fit one problem from every start (one compiled program), keep the best, estimate the
    error scales; then the result's quantities at the best fit (a second program). Both programs
    are loaded, or compiled, in the background at once (the post program's first, see below)."""
    sizes = _sizes([problem])
    prog = _fit_program(problem, opts, batched=False)
    post = _post_program(problem, batched=False)
    data = _data(problem, sizes)
    todo = problem.starts if starts is None else starts
    # both loaded, or compiled, in the background at once; the post program first: where they
    # are compiled, its XLA compile then runs on the other core while this thread traces the
    # solver (a second, single-threaded), and the solver's XLA compile, the longest, has the
    # cores to itself (they shared them when the solver went first)
    post.prefetch(*_post_args(problem, data), compile=True)
    if todo:
        prog.prefetch(_x0(todo[0]), data, problem.grid, compile=True)
    best = r = None
    for res in calls(lambda st: prog(_x0(st), data, problem.grid), todo, workers(len(todo))):
        r = _host(res, problem)
        if _better(r, best):
            best = r
    best = _with_post(post, problem, r if best is None else best, data)  # (None: no finite start)

    def refit(sigma, best):
        x0 = np.array([best.values[k] for k in problem.names])
        d = _data(problem, sizes, sigma)
        r = _host(prog(x0, d, problem.grid), problem)
        return _with_post(post, problem, r, d) if np.isfinite(r.chi2) else best

    problem, best = _refine(problem, best, refit)
    best, sigma, scales = _estimate_scales(problem, best, refit)
    return _finish(problem, best, sigma, scales)


def prefetch(problems: list, opts: FitOptions = FitOptions(), *, members: int | None = None) -> None:
    """Start loading, in the background, the compiled programs that ``fit_one(problems[0],
    opts)`` (``members`` None: the fit and its post quantities) or ``fit_many(problems, opts)``
    with ``members`` (data set, start) members will call (see ``Program.prefetch``), for a
    caller that knows it before it gets there (``fit_many`` itself prefetches its program while
    it builds the members)."""
    problem = problems[0]
    sizes = _sizes(problems)  # the buckets of the whole batch, as fit_many pads it
    x0 = _x0(problem.starts[0])
    data = _data(problem, sizes)
    if members is None:
        _fit_program(problem, opts, batched=False).prefetch(x0, data, problem.grid)
        _post_program(problem, batched=False).prefetch(*_post_args(problem, data))
    else:
        _prefetch_batch(_fit_program(problem, opts, batched=True), x0, data, problem.grid, members=members)
        # (the post program runs over problems, not members: the chunk sizes are hints, and agree
        # below CHUNK members)
        _prefetch_batch(_post_program(problem, batched=True), *_post_args(problem, data), members=members)


def _prefetch_batch(prog: Program, *args, members: int = 0, compile: bool = False) -> None:
    """Prefetch the batched ``prog`` at the chunk sizes that ``members`` members run in, for
    members shaped as ``args[:-1]`` (the last is the grid, shared). With several devices a batch
    is sharded over them (another program): nothing is prefetched."""
    import jax

    if jax.device_count() > 1:
        return
    *member, grid = args
    for size in sorted({size for _, _, size in _segments(members)}):
        prog.prefetch(*(_stack([a] * size) for a in member), grid, compile=compile)


def evaluate(problem: Problem, values: dict) -> Outcome:
    """The model at given parameter values (no fit): ``granjax simulate``."""
    sizes = _sizes([problem])
    k = len(problem.free)
    best = Start(values=dict(values), stderr={n: math.nan for n in problem.names}, cov=np.full((k, k), np.nan),
                 chi2=math.nan, converged=False, steps=0, codes={n: 0 for n in problem.names}, status=0,
                 free=problem.free)
    best = _with_post(_post_program(problem, batched=False), problem, best, _data(problem, sizes))
    out = _finish(problem, best, _raw_sigma(problem), {})
    out.status, out.message = ("no_solution", "the model has no solution at these parameter values") \
        if not out.exists else ("simulated", "model evaluated at the scene's parameter values")
    return out


# --------------------------------------------------------------------------------------------
# batches: many problems of one model, every (problem, start) a member of a vmapped call


def _stack(trees):
    import jax

    return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *trees)


_SHARDED: dict = {}


def _sharded(prog: Program, mesh, n_args: int):
    """``prog``'s batched fit over the devices of ``mesh``: the members' axis sharded over them
    (``NamedSharding``, as :func:`granjax.fit.fit_batch` does), each device running the vmapped
    fit on its own shard (``jax.shard_map``: nothing communicates), one jit per configuration.
    Kept in memory and in JAX's persistent compilation cache, not as a serialised executable
    (those are laid out for one device)."""
    import jax
    from jax.sharding import PartitionSpec as P

    from ..fit._batch import BATCH_AXIS

    if isinstance(prog, _Staged):  # its two programs, each sharded
        solve, finish = _sharded(prog.solve, mesh, n_args), _sharded(prog.finish, mesh, n_args + 1)
        return lambda x0, data, grid: finish(x0, data, solve(x0, data, grid), grid)
    key = (prog.name, repr(prog.key), mesh)
    if key not in _SHARDED:
        spread = P(BATCH_AXIS)
        _SHARDED[key] = jax.jit(jax.shard_map(prog.fn, mesh=mesh, in_specs=(spread,) * n_args + (P(),),
                                              out_specs=spread, check_vma=False))
    return _SHARDED[key]


def _mesh(chunks: int):
    """A one-axis mesh over as many devices of the default backend as there are ``chunks`` (at
    most all of them), or None for one: :func:`granjax.fit.fit_batch`'s own mesh of that many
    devices."""
    import jax

    from ..fit._batch import _mesh as batch_mesh

    return batch_mesh(max(1, min(chunks, len(jax.devices()))))


def _run_members(prog, members, grid, host, progress=None):
    """``members``: list of tuples of arrays (``(x0, data)`` for a fit program, ``(x_all, cov,
    data)`` for a post program); run in chunks of two fixed sizes (see :func:`_segments`), a
    last partial chunk padded with its last member; ``host(output)`` converts each member's
    output.

    With several devices, up to ``n_devices`` chunks of a size run at once, one per device (the
    members' axis sharded over them): each device fits the same chunks, of the same size, as
    one device would, so the results are bit for bit the one-device results."""
    results = []
    for start, stop, size in _segments(len(members)):
        results.extend(_run_chunks(prog, members[start:stop], size, grid, host, progress))
    return results


def _segments(n: int) -> list:
    """``(start, stop, chunk size)``: whole chunks of ``CHUNK``, then the rest in chunks of
    ``SMALL_CHUNK``. Two sizes only: each batched fit program is a long compile on a small CPU.
    The rest is not padded to a whole ``CHUNK``: every padded member of a vmapped fit
    costs as much as a real one. And a vmapped loop runs until its slowest member ends, so
    small chunks keep a few slow members from holding many fast ones; smaller chunks cost more
    calls, each with its own fixed cost (benchmarks/DESIGN.md, "Chunks of a scene batch")."""
    whole = n // CHUNK * CHUNK
    out = [(0, whole, CHUNK)] if whole else []
    if n > whole:
        out.append((whole, n, SMALL_CHUNK))
    return out


def _run_chunks(prog, members, size, grid, host, progress):
    import jax

    mesh = _mesh(-(-len(members) // size))
    step = size * (1 if mesh is None else mesh.devices.size)
    n_args = len(members[0])
    run = prog if mesh is None else _sharded(prog, mesh, n_args)

    def one(c):
        chunk = members[c:c + step]
        chunk = chunk + [chunk[-1]] * (step - len(chunk))
        args = tuple(_stack([m[j] for m in chunk]) for j in range(n_args))
        if mesh is not None:
            from jax.sharding import NamedSharding, PartitionSpec

            from ..fit._batch import BATCH_AXIS

            args = jax.device_put(args, NamedSharding(mesh, PartitionSpec(BATCH_AXIS)))
        return jax.device_get(run(*args, grid))

    offsets = range(0, len(members), step)
    results = []
    for c, res in zip(offsets, calls(one, offsets, workers(len(offsets), mesh=mesh))):
        n = min(step, len(members) - c)
        results.extend(host(_member(res, i)) for i in range(n))
        if progress is not None:
            progress(n)
    return results


def _with_posts(post: Program, items: list, grid) -> list:
    """Every fit of ``items`` (problem, fit, data) with its post quantities: one batched call of
    the post program (in chunks)."""
    members = [_post_member(p, r.values, r.cov, d) for p, r, d in items]
    return [_posted(r, o) for (_, r, _), o in zip(items, _run_members(post, members, grid, lambda o: o))]


def fit_many(problems: list, opts: FitOptions = FitOptions(), *, starts_of=None, progress=None) -> list:
    """Fit many problems of one static model (the same grid); ``starts_of(i)`` gives problem
    i's starts (default: each problem's own grid). Returns one :class:`Outcome` per problem."""
    if not problems:
        return []
    sizes = _sizes(problems)
    prog = _fit_program(problems[0], opts, batched=True)
    post = _post_program(problems[0], batched=True)
    grid = problems[0].grid
    starts = [starts_of(i) if starts_of is not None else p.starts for i, p in enumerate(problems)]
    first = next((i for i, st in enumerate(starts) if st), None)
    datas = [_data(p, sizes) for p in problems]
    if first is not None:  # the programs load (the post one compiles) while the members are built
        _prefetch_batch(prog, _x0(starts[first][0]), datas[first], grid, members=sum(len(st) for st in starts))
        _prefetch_batch(post, *_post_args(problems[first], datas[first]), members=len(problems), compile=True)
    members, owner = [], []
    for i, p in enumerate(problems):
        for st in starts[i]:
            members.append((_x0(st), datas[i]))
            owner.append(i)
    results = _run_members(prog, members, grid, lambda o: _host(o, problems[0]), progress)
    best = [None] * len(problems)
    for i, r in zip(owner, results):
        if _better(r, best[i]):
            best[i] = r
    for i, r in zip(owner, results):
        best[i] = r if best[i] is None else best[i]
    best = _with_posts(post, list(zip(problems, best, datas)), grid)
    problems = list(problems)
    for _ in range(_REFINE_ROUNDS):  # the weights' refinement (_refined), in batches
        moving = []
        for i, p in enumerate(problems):
            new = _refined(p, best[i])
            if new is not None:
                problems[i] = new
                moving.append(i)
        if not moving:
            break
        _refit_members(prog, post, problems, best, moving, [_data(problems[i], sizes) for i in moving], grid)
    sigma = [_raw_sigma(p) for p in problems]
    scales = [{} for _ in problems]
    multi = []
    for i, p in enumerate(problems):
        if any(b.estimated for b in p.blocks):
            if len(p.blocks) == 1:
                best[i], sigma[i], scales[i] = _estimate_scales(p, best[i], None)
            else:
                multi.append(i)
                scales[i] = {b.table: 1.0 for b in p.blocks if b.estimated}
    for _ in range(_MAX_SCALE_ROUNDS if multi else 0):
        moving = []
        for i in multi:
            scales[i], sigma[i], settled = _scale_round(problems[i], best[i], scales[i])
            if not settled:
                moving.append(i)
        if not moving:
            break
        _refit_members(prog, post, problems, best, moving, [_data(problems[i], sizes, sigma[i]) for i in moving],
                       grid)
    return [_finish(p, b, s, sc) for p, b, s, sc in zip(problems, best, sigma, scales)]


def _refit_members(prog, post, problems, best, moving, data, grid) -> None:
    """Refit problems ``moving`` on their new ``data`` from their last values, in one batch;
    ``best[i]`` is replaced where the refit has a finite chi2."""
    refit = [(np.array([best[i].values[k] for k in problems[i].names]), d) for i, d in zip(moving, data)]
    again = _run_members(prog, refit, grid, lambda o: _host(o, problems[0]))
    kept = [(i, r, d) for i, r, d in zip(moving, again, data) if np.isfinite(r.chi2)]
    for (i, _, _), r in zip(kept, _with_posts(post, [(problems[i], r, d) for i, r, d in kept], grid)):
        best[i] = r
