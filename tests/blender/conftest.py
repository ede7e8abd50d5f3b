import sys

import pytest

from ..conftest import ROOT

sys.path.insert(0, str(ROOT))
bpy = pytest.importorskip("bpy", reason="the Blender tier needs pip bpy (python3.11 dev.py test installs it)")


@pytest.fixture(scope="session", autouse=True)
def addon_registered():
    import addon

    addon.register()
    yield
    addon.unregister()


@pytest.fixture(autouse=True)
def empty_scene():
    bpy.ops.wm.read_homefile(use_empty=True)
    yield bpy.context.scene


def snapshot(scene):
    """What a failed or cancelled run must leave unchanged."""
    r = scene.render
    return (sorted(o.name for o in bpy.data.objects), sorted(m.name for m in bpy.data.meshes),
            scene.camera.name if scene.camera else None, r.engine, r.film_transparent, r.filepath)


class _Layout:
    """Records what a panel draws; every property it shows must exist."""

    use_property_split = False

    def __init__(self, drawn):
        self.drawn = drawn

    def prop(self, data, name, **_):
        assert hasattr(data, name), name
        self.drawn.append(name)

    def operator(self, idname, **kw):
        self.drawn.append(idname + (f":{kw['text']}" if "text" in kw else ""))
        return _Buttons()

    def label(self, *, text="", **_):
        self.drawn.append(f"label:{text}")

    def progress(self, *, text="", **_):
        self.drawn.append(f"progress:{text}")

    def row(self, **_):
        return self

    def box(self):
        return self


class _Buttons:
    """An operator button's properties, set as a panel sets them."""


def panel_rows(scene, panel: str = "VOLRECON_PT_reconstruct") -> list[str]:
    """The properties, operators (":" and their text) and labels ("label:") a panel draws for
    ``scene``, in order."""
    from types import SimpleNamespace

    from addon import panels

    drawn = []
    getattr(panels, panel).draw(SimpleNamespace(layout=_Layout(drawn)), SimpleNamespace(scene=scene))
    return drawn
