r"""granjax.plot: the figures a lab looks at before it believes a fit (matplotlib).

No global state: every function draws on the ``ax`` (or axes) it is given, or on a new
:class:`matplotlib.figure.Figure` that is never registered with pyplot, and returns the
figure. Nothing here changes rcParams or the backend. Save with ``fig.savefig(path)``; in a
notebook a returned figure displays itself.

Couette (shear cells, physics.md §1)
    :func:`couette_velocity` (log axis, error bars, fit, residual panel; non-positive creep
    velocities are masked and marked on the bottom edge), :func:`couette_regime`
    (exponential-to-Gaussian diagnostic: ln v against n and n²), :func:`couette_density`.
Incline (physics.md §2)
    :func:`incline_profile` (v(z) with the h^{3/2} law), :func:`incline_collapse` (master
    curve, one colour per angle), :func:`incline_h_stop` (fitted family with a 1-sigma band
    from the covariance via ``jax.jacfwd``; :func:`h_stop_band` gives the numbers),
    :func:`incline_hysteresis` (h_stop and h_start branches).
Fit diagnostics
    :func:`correlation_matrix`, :func:`profile_likelihood`, :func:`speed_vs_error`.
Scenes
    :func:`write_scene_plots` (called by the CLI: PNGs next to ``result.json``, each with a CSV
    of exactly what it draws), :func:`scene_figures` (the same as :class:`FigureData`, before
    drawing), :func:`render`.

``python -m granjax.plot --readme-figures docs/figures`` regenerates the README figures from
the example data in ``fits/``.
"""

from ._common import new_figure
from ._couette import couette_density, couette_regime, couette_velocity
from ._data import find_table
from ._diagnostics import correlation_matrix, profile_likelihood, speed_vs_error
from ._fitparts import correlation_of, fit_parts
from ._incline import (
    h_stop_band,
    incline_collapse,
    incline_h_stop,
    incline_hysteresis,
    incline_profile,
)
from ._scene import FigureData, Panel, Series, render, scene_figures, write_scene_plots

__all__ = [
    "correlation_matrix",
    "correlation_of",
    "couette_density",
    "couette_regime",
    "couette_velocity",
    "find_table",
    "fit_parts",
    "h_stop_band",
    "incline_collapse",
    "incline_h_stop",
    "incline_hysteresis",
    "incline_profile",
    "new_figure",
    "profile_likelihood",
    "speed_vs_error",
    "write_scene_plots",
    "FigureData",
    "Panel",
    "Series",
    "render",
    "scene_figures",
]
