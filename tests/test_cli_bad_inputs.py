"""The bad-input corpus (tests/data/bad_inputs/*): exit code 2, one paragraph naming file, row and
column, no traceback, no output written."""

from pathlib import Path

import pytest

from granjax.cli import main

CORPUS = Path(__file__).parent / "data" / "bad_inputs"
CASES = sorted(p.name for p in CORPUS.iterdir() if (p / "scene.toml").exists())


@pytest.fixture(autouse=True)
def _no_cache(monkeypatch):
    monkeypatch.setenv("GRANJAX_CACHE_DIR", "off")


def test_corpus_is_complete():
    needed = {"missing_column", "misnamed_column", "non_numeric", "nan_value", "negative_error",
              "duplicate_layers", "unknown_unit", "parameter_out_of_bounds", "too_few_points"}
    assert needed <= set(CASES)


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("command", ["fit", "validate"])
def test_bad_input_exit_2(case, command, tmp_path, capsys):
    scene = CORPUS / case / "scene.toml"
    out = tmp_path / "out"
    argv = [command, str(scene)] + (["--out", str(out), "--no-plots"] if command == "fit" else [])
    rc = main(argv)
    cap = capsys.readouterr()
    assert rc == 2, cap.err
    err = cap.err
    assert "Traceback" not in err and "Traceback" not in cap.out
    assert err.startswith("granjax: error: ")
    assert "\n\n" not in err.strip()  # one paragraph
    for needle in (CORPUS / case / "expect.txt").read_text().split("\n"):
        if needle:
            assert needle in " ".join(err.split()), (needle, err)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no partial or temporary output
