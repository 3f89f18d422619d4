"""The granjax CLI on good input: fit/simulate/validate/compare, help, atomic output."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from granjax.cli import main
from granjax.scene import schema

GOOD = Path(__file__).parent / "data" / "good"


@pytest.fixture(scope="module")
def couette_scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    for f in ("velocity.csv", "density.csv"):
        shutil.copy(GOOD / f, d / f)
    (d / "scene.toml").write_text(
        'scene = "couette"\nfidelity = "auto"\n[data.velocity]\npath = "velocity.csv"\n'
        '[data.density]\npath = "density.csv"\ncolumns = { rho = "solid_fraction" }\n')
    return d / "scene.toml"


def test_help_documents_everything(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for word in ("fit", "simulate", "validate", "compare", "result.json", "GRANJAX_CACHE_DIR",
                 "Exit codes", "profile_id", "error_model", "fidelity"):
        assert word in text


def test_no_command_is_usage_error(capsys):
    assert main([]) == 2


def test_fit_writes_result(couette_scene, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "res"
    assert main(["fit", str(couette_scene), "--out", str(out), "--no-plots"]) == 0
    d = json.loads((out / "result.json").read_text())
    import jsonschema

    jsonschema.validate(d, schema("result"))
    assert d["options"]["fidelity"] in ("one_sided", "symmetric", "coupled")
    assert d["options"]["fidelity_reason"]
    assert set(d["parameters"]) == {"log_v0", "lam", "lam_star", "rho_cp", "a"}
    assert "sigma" in d["derived"]
    for f in ("velocity.csv", "density.csv", "model.csv"):
        assert (out / f).exists()
    # second fit replaces the folder atomically, leaving no temporary folders behind
    assert main(["fit", str(couette_scene), "--out", str(out), "--no-plots", "-q"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "res"]
    assert any((tmp_path / "cache").iterdir())  # persistent compilation cache was used


def test_validate_and_simulate(couette_scene, tmp_path, capsys):
    assert main(["validate", str(couette_scene)]) == 0
    assert "valid couette scene" in capsys.readouterr().out
    out = tmp_path / "sim"
    assert main(["simulate", str(couette_scene), "--out", str(out), "--no-plots"]) == 0
    d = json.loads((out / "result.json").read_text())
    assert d["status"] == "simulate"
    assert (out / "model.csv").exists()


def test_compare_ranks(couette_scene, tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", str(couette_scene), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "exponential" in text and "gaussian" in text and "granjax" in text
    assert (out / "compare.csv").exists()


def test_console_script_module_runs():
    r = subprocess.run([sys.executable, "-m", "granjax.cli", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and "granjax" in r.stdout
