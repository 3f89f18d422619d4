"""Tables are padded to size buckets (issue 39, "shapes that do not recompile"): a ``keep`` filter
sizes the programs for the table before the filter (granjax.scene._load.Extent), so changing
or adding a filter reuses the compiled programs, and the filtered fit is the fit of the rows
it keeps (the padded rows are masked; the grid beyond the deepest kept layer does not enter a
model recursed from the moving wall)."""

from __future__ import annotations

import numpy as np
import pytest

from granjax import _cache, couette
from granjax.scene import fit_scene

BEAD_MM = 2.0


def _write(folder, name, n, v):
    # distances in mm from the moving wall, rows shuffled, as a lab's file might be
    order = np.random.default_rng(3).permutation(len(n))
    lines = ["y_mm,v"] + [f"{BEAD_MM * n[i]:.1f},{float(v[i])!r}" for i in order]
    (folder / name).write_text("\n".join(lines) + "\n")


def _scene(folder, name, table, keep=""):
    (folder / name).write_text(f"""scene = "couette"
fidelity = "symmetric"
[units]
length = "mm"
bead_diameter = {BEAD_MM}
[data.velocity]
path = "{table}"
columns = {{ y = "y_mm" }}
error_model = {{ relative = 0.03, floor = 1e-6 }}
{keep}
""")
    return folder / name


@pytest.mark.slow
def test_a_keep_filter_reuses_the_whole_tables_programs(tmp_path, monkeypatch):
    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path / "cache"))
    n = np.arange(40.0)
    truth = couette.profile(n, lam=10.0, lam_star=1.5, log_v0=0.0, fidelity="symmetric")
    v = np.exp(np.asarray(truth.log_v)) * (1 + 0.03 * np.random.default_rng(1).normal(size=n.size))
    _write(tmp_path, "all.csv", n, v)
    kept = n <= 20  # 21 of 40 rows: another row bucket (32, not 64) and another grid (32, not 64)
    _write(tmp_path, "kept.csv", n[kept], v[kept])

    whole = fit_scene(_scene(tmp_path, "whole.toml", "all.csv"))
    before = dict(_cache.compile_stats)
    cut = fit_scene(_scene(tmp_path, "cut.toml", "all.csv", "keep = { y_mm = { max = 40.0 } }"))
    assert _cache.compile_stats["compiled"] == before["compiled"]  # nothing compiled
    assert _cache.compile_stats["reused"] > before["reused"]
    assert cut.options["layers_computed"] == whole.options["layers_computed"] == 64

    # the same rows as a table of their own: padded to their own buckets, the same fit
    alone = fit_scene(_scene(tmp_path, "alone.toml", "kept.csv"))
    assert alone.options["layers_computed"] == 32
    assert cut.statistics.n_points == alone.statistics.n_points == 21
    assert cut.statistics.converged and alone.statistics.converged
    np.testing.assert_allclose(cut.statistics.chi2, alone.statistics.chi2, rtol=1e-9)
    for name in ("log_v0", "lam", "lam_star"):
        a, b = cut.parameters[name], alone.parameters[name]
        np.testing.assert_allclose(a.value, b.value, rtol=1e-9, err_msg=name)
        np.testing.assert_allclose(a.stderr, b.stderr, rtol=1e-6, err_msg=name)
    assert whole.statistics.n_points == 40


@pytest.mark.slow
def test_an_incline_flow_filter_reuses_the_programs(tmp_path, monkeypatch):
    """fits/dem_chute_flows (12 runs, 10 flowing) without the runs below 22.5 degrees: 8 runs, all
    flowing, a smaller bucket for the flow block (8, not 16) but for the filter."""
    import shutil

    from .conftest import FITS

    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path / "cache"))
    folder = tmp_path / "chute"
    shutil.copytree(FITS / "dem_chute_flows", folder, ignore=shutil.ignore_patterns("out"))
    text = (folder / "scene.toml").read_text()
    assert 'path = "chute_flows.csv"\n' in text
    (folder / "cut.toml").write_text(text.replace('path = "chute_flows.csv"\n', 'path = "chute_flows.csv"\n'
                                                  'keep = { theta_deg = { min = 22.5 } }\n'))
    lines = (folder / "chute_flows.csv").read_text().splitlines()
    header = lines[0].split(",")
    kept = [ln for ln in lines[1:] if float(ln.split(",")[header.index("theta_deg")]) >= 22.5]
    assert len(kept) == 8 and len(lines) == 13
    (folder / "kept.csv").write_text("\n".join([lines[0], *kept]) + "\n")
    (folder / "alone.toml").write_text(text.replace('path = "chute_flows.csv"', 'path = "kept.csv"'))

    fit_scene(folder / "scene.toml")
    before = dict(_cache.compile_stats)
    cut = fit_scene(folder / "cut.toml")
    assert _cache.compile_stats["compiled"] == before["compiled"]
    alone = fit_scene(folder / "alone.toml")
    assert _cache.compile_stats["compiled"] > before["compiled"]  # its own (smaller) buckets
    assert cut.statistics.converged and cut.statistics.n_points == alone.statistics.n_points == 8
    np.testing.assert_allclose(cut.statistics.chi2, alone.statistics.chi2, rtol=1e-9)
    for name, a in cut.parameters.items():
        np.testing.assert_allclose(a.value, alone.parameters[name].value, rtol=1e-9, err_msg=name)


def test_a_dropped_outlier_does_not_size_the_grid(tmp_path, monkeypatch):
    """A keep filter that drops a row far beyond the data (a junk layer index) sizes the programs
    for the rows it keeps: a filtered table is sized for the whole one only where it keeps at
    least a quarter of its depth and rows (granjax.scene._load.EXTENT_FACTOR)."""
    from granjax.scene import load_scene

    monkeypatch.setenv("GRANJAX_CACHE_DIR", "off")
    n = np.arange(20.0)
    v = np.exp(np.asarray(couette.profile(n, lam=10.0, lam_star=1.5, fidelity="one_sided").log_v))
    rows = [f"{int(a)},{float(b)!r}" for a, b in zip(n, v)] + ["999999,1e-9"]
    (tmp_path / "v.csv").write_text("n,v\n" + "\n".join(rows) + "\n")
    (tmp_path / "s.toml").write_text('scene = "couette"\nfidelity = "one_sided"\n[data.velocity]\n'
                                     'path = "v.csv"\nerror_model = { relative = 0.03, floor = 1e-9 }\n'
                                     'keep = { n = { max = 100 } }\n')
    table = load_scene(tmp_path / "s.toml").tables["velocity"]
    assert table.n_rows == 20 and table.extent is not None
    assert table.extent.n_max is None and table.extent.rows == 21  # 21 rows: within a factor 4 of 20
    res = fit_scene(tmp_path / "s.toml")
    assert res.options["layers_computed"] == 32 and res.statistics.n_points == 20
