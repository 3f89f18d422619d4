"""``python -m benchmarks.run --only NAME`` rewrites its sections and keeps the others."""

import json

from benchmarks import run


def test_only_keeps_the_sections_it_does_not_rerun(tmp_path):
    names = [n for n, _ in run.sections()]
    body = "# granjax benchmarks\n\nMachine: x\n\n" + "".join(
        f"## {i}. Section {n}\n\ntext of {n}\n\n" for i, n in enumerate(names, start=1))
    (tmp_path / "RESULTS.md").write_text(body)
    (tmp_path / "results.json").write_text(json.dumps({"machine": {}, **{n: {"v": i} for i, n in enumerate(names)}}))
    blocks, heads = run._kept(tmp_path, ["lab", "fitting"])
    assert sorted(blocks) == sorted(n for n in names if n not in ("lab", "fitting"))
    assert all(f"text of {n}" in blocks[n] and blocks[n].startswith(f"## ") for n in blocks)
    assert heads == {n: {"v": i} for i, n in enumerate(names) if n in blocks}
    assert run._kept(tmp_path, None) == ({}, {})  # a whole run writes every section anew


def test_every_design_note_a_docstring_cites_exists():
    """Docstrings say what and why; the numbers behind a choice are in benchmarks/DESIGN.md, under
    the heading a docstring cites as ``benchmarks/DESIGN.md, "Heading"``."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    headings = {m.group(1).strip() for m in re.finditer(r"^## ([^(\n]+)", (root / "benchmarks" / "DESIGN.md")
                                                      .read_text(encoding="utf-8"), re.M)}
    cited = {}
    for path in (root / "granjax").rglob("*.py"):
        text = re.sub(r"\s*\n\s*#?\s*", " ", path.read_text(encoding="utf-8"))  # citations wrap lines
        for m in re.finditer(r'benchmarks/DESIGN\.md, "([^"]+)"', text):
            cited.setdefault(m.group(1), path.relative_to(root).as_posix())
    assert len(cited) >= 8
    missing = {k: v for k, v in cited.items() if k not in headings}
    assert not missing, f"cited in docstrings but not a heading of benchmarks/DESIGN.md: {missing}"
