"""``python -m addon scene.blend --save out.blend --ply mesh.ply --report r.json`` with pip bpy."""

import sys

import bpy  # noqa: F401  (bpy must load before the add-on registers)

from . import cli, register

register()
sys.exit(cli.run(sys.argv[1:]))
