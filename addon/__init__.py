"""volrecon for Blender: reconstruct a mesh from the scene's cameras (sidebar > Reconstruct)."""

import bpy

from . import operators, panels, preferences, properties, render_cache, sequence

CLASSES = preferences.CLASSES + operators.CLASSES + panels.CLASSES
_cli_handle = None


def _kernel_cache(prefs) -> str | None:
    chosen = bpy.path.abspath(prefs.kernel_cache) if prefs is not None and prefs.kernel_cache else None
    if chosen is None:
        try:
            chosen = bpy.utils.extension_path_user(__package__, path="warp_cache", create=True)
        except (ValueError, AttributeError, OSError):  # a plain module, not an extension, or read-only
            return None
    folder, warning = preferences.writable_folder(chosen, "volrecon-warp-cache")
    if warning:
        print(warning)
    return folder


def register():
    import volrecon.device

    properties.register()
    render_cache.watch()
    sequence.watch()
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    prefs = preferences.preferences()
    cache = _kernel_cache(prefs)
    try:
        volrecon.device.configure(kernel_cache_dir=cache)
    except RuntimeError:  # re-registered after a solve: Warp keeps the folder it started with
        pass
    if prefs is not None:
        preferences.apply_gpu_memory_cap(prefs, bpy.context)
    global _cli_handle
    from . import cli

    _cli_handle = bpy.utils.register_cli_command("volrecon", cli.cli_command)


def unregister():
    global _cli_handle
    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
    render_cache.unwatch()
    sequence.unwatch()
    properties.unregister()
