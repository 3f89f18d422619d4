"""Progress of long work where stderr is not a terminal: a line every few seconds (fits done,
fidelity, elapsed); -q and progress=False silence it."""

import numpy as np
import pytest

from granjax.cli import main
from granjax.scene import _api, fit_scene

SCENE = 'scene = "couette"\nfidelity = "one_sided"\n[data.velocity]\npath = "runs.csv"\n'


@pytest.fixture
def campaign(tmp_path, monkeypatch):
    monkeypatch.setenv("GRANJAX_CACHE_DIR", "off")
    rows = ["profile_id,n,v,v_err"]
    for k in range(6):
        v = np.exp(-np.arange(8) / (2.0 + k / 3))
        rows += [f"r{k},{i},{a!r},{0.02 * a + 1e-4!r}" for i, a in enumerate(v.tolist())]
    (tmp_path / "runs.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "scene.toml").write_text(SCENE)
    monkeypatch.setattr(_api, "PROGRESS_LINE_S", 0.0)  # a line at every update
    return tmp_path / "scene.toml"


@pytest.mark.slow
def test_lines_where_stderr_is_not_a_terminal(campaign, capsys):
    fit_scene(campaign)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("granjax: ")]
    assert lines and all("6 profiles (one_sided)" in ln or "again" in ln for ln in lines)
    assert any("fitted 6 profiles (one_sided): 6 of 6 fits" in ln for ln in lines)


@pytest.mark.slow
def test_progress_false_and_quiet_print_nothing(campaign, capsys, tmp_path):
    fit_scene(campaign, progress=False)
    assert capsys.readouterr().err == ""
    assert main(["fit", str(campaign), "--out", str(tmp_path / "o"), "--no-plots", "-q"]) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and cap.out == ""
