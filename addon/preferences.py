"""The add-on's preferences: the default device, a cap on GPU memory, where Warp caches kernels."""

import os
import tempfile

import bpy

from .properties import DEVICE_ITEMS

PACKAGE = __package__


def preferences():
    """The preferences of the enabled add-on, or None when it runs as a plain module (tests)."""
    addon = bpy.context.preferences.addons.get(PACKAGE)
    return addon.preferences if addon is not None else None


def apply_gpu_memory_cap(self, context):
    import volrecon.device

    cap = int(self.gpu_memory_cap_gb * 1e9) if self.gpu_memory_cap_gb > 0 else None
    volrecon.device.configure(gpu_memory_cap=cap)


def writable_folder(path: str | None, fallback_name: str) -> tuple[str, str | None]:
    """``path`` if it can be written (made if missing), else a folder in the temp directory, and
    the warning to give then."""
    if path:
        try:
            os.makedirs(path, exist_ok=True)
            if os.access(path, os.W_OK):
                return path, None
        except OSError:
            pass
    fallback = os.path.join(tempfile.gettempdir(), fallback_name)
    os.makedirs(fallback, exist_ok=True)
    warning = f"volrecon: cannot write the kernel cache folder {path!r}; using {fallback}" if path else None
    return fallback, warning


class VOLRECON_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = PACKAGE

    device: bpy.props.EnumProperty(name="Device", items=DEVICE_ITEMS, default="auto",
                                   description="Where a scene whose Device is Auto runs")
    gpu_memory_cap_gb: bpy.props.FloatProperty(
        name="GPU Memory Cap (GB)", default=0.0, min=0.0, soft_max=80.0, update=apply_gpu_memory_cap,
        description="A run that would plan more GPU memory than this runs on the CPU instead (0: no cap)")
    kernel_cache: bpy.props.StringProperty(
        name="Kernel Cache", subtype="DIR_PATH", default="",
        description="Where Warp keeps compiled kernels (empty: the extension's user folder); read at startup")

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "device")
        layout.prop(self, "gpu_memory_cap_gb")
        layout.prop(self, "kernel_cache")
        layout.label(text="A new kernel cache folder takes effect when Blender starts again.")


CLASSES = [VOLRECON_AP_preferences]
