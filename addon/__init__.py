"""volrecon for Blender: reconstruct a mesh from the scene's cameras (sidebar > Reconstruct)."""

import bpy

from . import operators, panels, properties

CLASSES = operators.CLASSES + panels.CLASSES
_cli_handle = None


def _kernel_cache() -> str | None:
    try:
        return bpy.utils.extension_path_user(__package__, path="warp_cache", create=True)
    except (ValueError, AttributeError):  # loaded as a plain module, not as an extension
        return None


def register():
    import volrecon.device

    cache = _kernel_cache()
    if cache:
        volrecon.device.configure(kernel_cache_dir=cache)
    properties.register()
    for cls in CLASSES:
        bpy.utils.register_class(cls)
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
    properties.unregister()
