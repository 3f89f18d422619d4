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
