"""The README's Python examples run as written (from the repository root, in order, one namespace).

The multi-host example is not run: it needs several processes joined by jax.distributed
(tests/test_sharding.py runs that layout)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _blocks():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


@pytest.mark.slow
def test_readme_python_examples_run(capsys, monkeypatch, tmp_path):
    """Run where the README's relative paths resolve (fits/ beside the working folder) and what
    they write (out/) lands in a temporary folder, not in the repository."""
    blocks = _blocks()
    assert len(blocks) >= 3
    (tmp_path / "fits").symlink_to(ROOT / "fits", target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    ran = 0
    for code in blocks:
        if "jax.distributed.initialize" in code:
            continue
        exec(compile(code, "README.md", "exec"), namespace)  # noqa: S102 - the README's own code
        ran += 1
    assert ran == len(blocks) - 1
    out = capsys.readouterr().out
    # what the examples print: a posterior summary, a scene report and a fit report
    assert "tau" in out and "r_hat" in out.lower().replace("-", "_")
    assert "Couette velocity" in out and "lam_star" in out
    assert (tmp_path / "out" / "result.json").is_file()


def test_readme_jupyter_commands_come_with_the_extras():
    """Every `jupyter <command>` the README gives to run is a console script of a package that the
    `notebooks` and `test` extras install (issue 40: `jupyter nbconvert` was not one of them)."""
    import tomllib
    from importlib.metadata import entry_points

    text = (ROOT / "README.md").read_text(encoding="utf-8")
    commands = set(re.findall(r"`\.venv/bin/jupyter ([a-z]+)", text))
    assert commands == {"execute"}
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["optional-dependencies"]
    scripts = {e.name: e.dist.name for e in entry_points(group="console_scripts")}
    for command in commands:
        dist = scripts.get(f"jupyter-{command}")
        # the test environment is installed with the test extras: a README command they do not
        # bring is missing here too
        assert dist is not None, f"jupyter-{command} is not installed by the test extras"
        for extra in ("notebooks", "test"):
            names = {re.split(r"[<>=\[ ;]", req, maxsplit=1)[0].lower() for req in extras[extra]}
            assert dist.lower() in names, (command, dist, extra)
