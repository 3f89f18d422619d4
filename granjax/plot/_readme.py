"""The README figures, drawn from :func:`granjax.fit_scene` on the scenes they name.

``python -m granjax.plot --readme-figures docs/figures`` fits ``fits/dem_shear_U0.1`` (Couette:
velocity profile and density profile of one joint fit) and ``fits/dem_chute_flows`` (incline:
the master-curve collapse and h_stop(theta) with its band), and writes ``couette.png`` and
``incline.png`` with their data as ``couette.csv`` and ``incline.csv`` (panel, series, x, y,
y_err): the very figures ``granjax fit`` draws for those scenes, two panels side by side.
"""

from __future__ import annotations

from pathlib import Path

from ._data import fits_root
from ._scene import DPI, FigureData, render, scene_figures

#: README figure -> (scene folder in fits/, the scene figures whose first panel it shows)
README_FIGURES = {
    "couette": ("dem_shear_U0.1", ("couette_velocity", "couette_density")),
    "incline": ("dem_chute_flows", ("incline_collapse", "incline_h_stop")),
}


def _side_by_side(stem, title, figures) -> FigureData:
    panels, series = [], []
    for fd in figures:
        first = fd.panels[0]
        panels.append(first)
        series += [s for s in fd.series if s.panel == first.name]
    return FigureData(stem, title, panels, series, grid=(1, len(panels)), size=(5.2 * len(panels), 4.4))


def readme_figure(name, root=None):
    """``(FigureData, SceneResult)`` of README figure ``name`` (see :data:`README_FIGURES`)."""
    from ..scene import fit_scene

    folder, stems = README_FIGURES[name]
    root = Path(root) if root is not None else fits_root()
    result = fit_scene(root / folder / "scene.toml", progress=False)
    figs = {fd.stem: fd for fd in scene_figures(result)}
    title = f"{result.title} (fits/{folder})"
    return _side_by_side(name, title, [figs[s] for s in stems]), result


def write_readme_figures(out_dir, root=None) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in README_FIGURES:
        fd, _ = readme_figure(name, root)
        render(fd).savefig(out / f"{name}.png", dpi=DPI - 20, metadata={"Software": None})
        fd.to_csv(out / f"{name}.csv")
        paths.append(out / f"{name}.png")
    return paths
