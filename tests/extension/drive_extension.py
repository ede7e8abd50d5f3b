"""Run in a fresh process with pip bpy: install the built zip as a user would, enable it, build a
sample scene and press Reconstruct. Prints one JSON line for the test to check.

    python drive_extension.py volrecon-0.1.0.zip
"""

import json
import sys
from pathlib import Path

import bpy  # noqa: I001  (bpy first: it puts Blender's own modules on the path)
import addon_utils

zip_path = Path(sys.argv[1]).resolve()
repo = bpy.context.preferences.extensions.repos.get("user_default")
result = bpy.ops.extensions.package_install_files(filepath=str(zip_path), repo="user_default",
                                                  enable_on_install=True)
module = "bl_ext.user_default.volrecon"
enabled = addon_utils.check(module)[1]

import volrecon  # noqa: E402  (importable only through the extension's wheels here)

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from sample_scenes import scenes  # noqa: E402

prefs = bpy.context.preferences.addons[module].preferences
prefs.device = "cpu"  # a scene left on Auto runs where the preferences say
prefs.gpu_memory_cap_gb = 2.5
import volrecon.device  # noqa: E402

cap = volrecon.device._gpu_memory_cap
scene = scenes.build("sphere", cameras=12, size=(128, 96), samples=1)
scene.volrecon.resolution = 64
op = bpy.ops.volrecon.reconstruct()
obj = scene.volrecon.result
report = json.loads(obj["volrecon_report"]) if obj is not None else None
print("EXTENSION_RESULT " + json.dumps({
    "install": sorted(result), "enabled": bool(enabled), "operator": sorted(op),
    "volrecon_file": volrecon.__file__, "repo_dir": repo.directory if repo else None,
    "object": obj.name if obj else None, "collection": obj.users_collection[0].name if obj else None,
    "faces": len(obj.data.polygons) if obj else 0, "report": report, "gpu_memory_cap": cap,
    "kernel_cache": volrecon.device._kernel_cache_dir}))
