"""Execute every notebook in notebooks/ top to bottom; a cell error fails the test.

Notebooks run with the repository root as working directory (they find their data in fits/
via ``granjax.plot.find_table``, which also looks in parent folders). Each must finish well
within the per-cell timeout on a small CPU.
"""

import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def test_notebooks_exist():
    names = {p.name for p in NOTEBOOKS}
    assert {"01_couette_fit.ipynb", "02_incline_collapse.ipynb", "03_speed_vs_error.ipynb"} <= names


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path):
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=120, kernel_name="python3",
                                     resources={"metadata": {"path": str(ROOT)}})
    t = time.perf_counter()
    client.execute()  # raises CellExecutionError on the first failing cell
    elapsed = time.perf_counter() - t
    print(f"{path.name}: {elapsed:.1f} s")
    assert elapsed < 120
