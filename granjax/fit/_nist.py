"""Reader and models of the NIST StRD nonlinear-regression problems (validation of the fit engine).

``load_nist(path)`` parses one ``.dat`` file of the NIST Statistical Reference Datasets in its
fixed layout (see ``tests/data/nist_strd/README.md``); ``NIST_MODELS`` holds each problem's model
as a JAX function ``model(b, x) -> y`` with ``b`` the tuple ``(b1, b2, ...)``. Nelson's model is
written for ``log(y)``: its ``y`` is returned already logged, as the certified values refer to it.
"""

from __future__ import annotations

import dataclasses
import pathlib
import re

import jax.numpy as jnp
import numpy as np

from .._errors import DataError

__all__ = ["NIST_MODELS", "NistProblem", "load_nist"]

_ROSZMAN_PI = 3.141592653589793238462643383279


def _rational(num, den):
    def model(b, x):
        return jnp.polyval(jnp.stack(b[:num][::-1]), x) / jnp.polyval(
            jnp.concatenate([jnp.stack(b[num : num + den][::-1]), jnp.ones(1, x.dtype)]), x
        )

    return model


def _exp_sum(b, x):
    return sum(b[2 * k] * jnp.exp(-b[2 * k + 1] * x) for k in range(3))


def _gauss(b, x):
    def peak(a, mu, width):
        return a * jnp.exp(-((x - mu) ** 2) / width**2)

    return b[0] * jnp.exp(-b[1] * x) + peak(*b[2:5]) + peak(*b[5:8])


def _enso(b, x):
    def wave(cos_amp, sin_amp, period):
        phase = 2 * jnp.pi * x / period
        return cos_amp * jnp.cos(phase) + sin_amp * jnp.sin(phase)

    return b[0] + wave(b[1], b[2], 12.0) + wave(b[4], b[5], b[3]) + wave(b[7], b[8], b[6])


def _saturation(b, x):
    return b[0] * (1 - jnp.exp(-b[1] * x))


NIST_MODELS = {
    "Bennett5": lambda b, x: b[0] * (b[1] + x) ** (-1 / b[2]),
    "BoxBOD": _saturation,
    "Chwirut1": lambda b, x: jnp.exp(-b[0] * x) / (b[1] + b[2] * x),
    "Chwirut2": lambda b, x: jnp.exp(-b[0] * x) / (b[1] + b[2] * x),
    "DanWood": lambda b, x: b[0] * x ** b[1],
    "ENSO": _enso,
    "Eckerle4": lambda b, x: (b[0] / b[1]) * jnp.exp(-0.5 * ((x - b[2]) / b[1]) ** 2),
    "Gauss1": _gauss,
    "Gauss2": _gauss,
    "Gauss3": _gauss,
    "Hahn1": _rational(4, 3),
    "Kirby2": _rational(3, 2),
    "Lanczos1": _exp_sum,
    "Lanczos2": _exp_sum,
    "Lanczos3": _exp_sum,
    "MGH09": lambda b, x: b[0] * (x**2 + x * b[1]) / (x**2 + x * b[2] + b[3]),
    "MGH10": lambda b, x: b[0] * jnp.exp(b[1] / (x + b[2])),
    "MGH17": lambda b, x: b[0] + b[1] * jnp.exp(-x * b[3]) + b[2] * jnp.exp(-x * b[4]),
    "Misra1a": _saturation,
    "Misra1b": lambda b, x: b[0] * (1 - (1 + b[1] * x / 2) ** (-2)),
    "Misra1c": lambda b, x: b[0] * (1 - (1 + 2 * b[1] * x) ** (-0.5)),
    "Misra1d": lambda b, x: b[0] * b[1] * x / (1 + b[1] * x),
    "Nelson": lambda b, x: b[0] - b[1] * x[0] * jnp.exp(-b[2] * x[1]),
    "Rat42": lambda b, x: b[0] / (1 + jnp.exp(b[1] - b[2] * x)),
    "Rat43": lambda b, x: b[0] / (1 + jnp.exp(b[1] - b[2] * x)) ** (1 / b[3]),
    "Roszman1": lambda b, x: b[0] - b[1] * x - jnp.arctan(b[2] / (x - b[3])) / _ROSZMAN_PI,
    "Thurber": _rational(4, 3),
}


@dataclasses.dataclass(frozen=True)
class NistProblem:
    """One NIST StRD problem: data, both starting points and the certified results."""

    name: str
    x: np.ndarray  # (n,) or, for Nelson, (2, n)
    y: np.ndarray  # (n,); for Nelson log(y)
    starts: tuple[tuple[float, ...], tuple[float, ...]]
    certified_values: tuple[float, ...]
    certified_stderr: tuple[float, ...]
    certified_rss: float
    dof: int

    @property
    def model(self):
        return NIST_MODELS[self.name]


_PARAM_LINE = re.compile(r"^\s*b(\d+)\s*=\s*(\S+)\s+(\S+)\s+(\S+)\s+(\S+)\s*$")
_DATA_RANGE = re.compile(r"Data\s*\(lines\s+(\d+)\s+to\s+(\d+)\)")


def _certified(lines, label, path):
    for line in lines:
        if line.strip().startswith(label):
            return float(line.split(":")[1])
    raise DataError(f"{path}: no line '{label}'")


def load_nist(path) -> NistProblem:
    """Parse one NIST StRD nonlinear-regression ``.dat`` file."""
    path = pathlib.Path(path)
    lines = path.read_text().splitlines()
    params = [m.groups() for m in map(_PARAM_LINE.match, lines[40:60]) if m]
    if not params:
        raise DataError(f"{path}: no parameter lines 'bK = ...' from line 41")
    cols = np.array([[float(v) for v in p[1:]] for p in params])
    match = _DATA_RANGE.search("\n".join(lines[:10]))
    if match is None:
        raise DataError(f"{path}, header: no 'Data (lines A to B)'")
    first, last = int(match.group(1)), int(match.group(2))
    try:
        data = np.array([[float(v) for v in line.split()] for line in lines[first - 1 : last]])
    except ValueError as err:
        raise DataError(f"{path}, lines {first}-{last}: {err}") from None
    name = path.stem
    y, x = data[:, 0], data[:, 1:].T
    if name == "Nelson":
        y = np.log(y)
    else:
        x = x[0]
    return NistProblem(
        name=name,
        x=x,
        y=y,
        starts=(tuple(cols[:, 0]), tuple(cols[:, 1])),
        certified_values=tuple(cols[:, 2]),
        certified_stderr=tuple(cols[:, 3]),
        certified_rss=_certified(lines, "Residual Sum of Squares", path),
        dof=int(_certified(lines, "Degrees of Freedom", path)),
    )
