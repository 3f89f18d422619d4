"""The registry of scene kinds (granjax.scene.register_kind): its checks of a declaration, and
plugin kinds loaded from the entry-point group granjax.scene_kinds."""

import pytest

from granjax.cli import main
from granjax.scene import TableSpec, register_kind, unregister_kind

from .test_third_kind import ROW, Decay, scene  # noqa: F401  (the fixture registers Decay)


def test_registering_checks_the_declaration(scene):
    with pytest.raises(ValueError, match="registered already"):
        register_kind(Decay())
    with pytest.raises(ValueError, match="built-in"):
        unregister_kind("couette")

    class Clash(Decay):
        name = "clash"
        tables = {"velocity": TableSpec("couette_velocity", "v", "v_err", row_schema=ROW)}

    with pytest.raises(ValueError, match="already those of 'couette'"):
        register_kind(Clash())


def test_a_plugin_kind_loads_from_its_entry_point(tmp_path, monkeypatch, capsys):
    """A scene naming a kind that an installed package declares in the entry-point group
    granjax.scene_kinds: loaded when the scene names it, then validated like any other; a plugin
    that fails to load is named with why (exit 2)."""
    from importlib import metadata

    from granjax.scene import _kind

    eps = [metadata.EntryPoint("decay", "tests.test_kind_registry:PLUGIN", _kind.ENTRY_POINTS),
           metadata.EntryPoint("broken", "no_such_module_xyz:KIND", _kind.ENTRY_POINTS)]
    monkeypatch.setattr(metadata, "entry_points", lambda group=None: [e for e in eps if e.group == group])
    monkeypatch.setitem(_kind._STATE, "entry_points", False)
    monkeypatch.setattr(_kind, "_FAILED", {})
    (tmp_path / "signal.csv").write_text("x,y,y_err\n0,1,0.1\n1,0.5,0.1\n2,0.2,0.1\n")
    (tmp_path / "scene.toml").write_text('scene = "decay"\n[data.signal]\npath = "signal.csv"\n')
    try:
        assert main(["validate", str(tmp_path / "scene.toml")]) == 0
    finally:
        unregister_kind("decay")
    (tmp_path / "scene.toml").write_text('scene = "broken"\n[data.signal]\npath = "signal.csv"\n')
    capsys.readouterr()
    assert main(["validate", str(tmp_path / "scene.toml")]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "'broken' is a plugin" in err and "no_such_module_xyz" in err


PLUGIN = Decay()
