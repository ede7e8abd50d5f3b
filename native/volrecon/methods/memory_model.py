"""What a run costs in memory: per stage, bytes above what the process held when the run began.

Each stage's peak is a sum of terms that its arrays scale with:

- ``N``: voxels of the grid; ``D``: voxels of the visual hull (``fill`` of N; 1 for an object
  that fills the box, the most a run can cost, which is what is checked before any pixel);
- ``P``: pixels of all views; ``VD``: a per-view array over the hull (convex's constraint rays);
- ``F``: faces of the mesh, estimated as 5 fill^(2/3) times the grid's three face areas (on the
  visual hulls of bench/memory.py's scenes, within 25 % of the faces marching cubes made);
- ``L``: voxels of the height-field layout (graph cut); ``MB``: a megabyte.

The coefficients (bytes per unit of each term) were measured, not derived: ``bench/memory.py``
runs whole runs of its ``FIT_CASES`` (glibc giving large blocks back at once, the host's peak and
the GPU pool's high-water mark reset at every stage) and fits each stage's peak by non-negative
least squares on its relative error (``python3.11 dev.py bench --method memory --fit``). Its
``CASES``, other scenes and sizes, check the result.

Three tables: a run on the CPU (``cpu``: the host, the device's arrays included), and a run on a
GPU, its host side (``gpu_host``) and the GPU (``gpu_device``).
"""

from __future__ import annotations

from .base import RunPlan, StageMemory

# CPU: this project's 2-core machine, bench/memory.py's FIT_CASES at 09df327.
CPU = {
    "pipeline": {
        "carve": {"N": 4.17, "P": 2.63, "F": 43.8},
        "mesh": {"N": 8.79, "P": 0.96, "F": 213.3, "MB": 1.14},
        "colors": {"N": 9.13, "P": 27.4, "F": 52.0},
        "metrics": {"N": 4.39, "P": 17.1, "F": 45.1, "MB": 0.55},
    },
    "convex": {
        "photo": {"N": 11.41, "D": 47.97, "P": 11.35},
        "constraints": {"N": 10.22, "D": 59.92, "VD": 3.76, "P": 1.5},
        "optimize": {"N": 25.42, "D": 91.07, "VD": 3.78, "P": 1.71},
        "colors": {"D": 53.94, "P": 28.0, "F": 20.1},
    },
    # The carved voxels' colour sums live on until the mesh is coloured from them.
    "space_carving": {
        "sweeps": {"N": 61.5, "P": 17.7},
        "mesh": {"N": 76.9, "P": 13.6, "MB": 1.41},
        "colors": {"N": 79.3, "P": 17.1, "MB": 0.89},
        "metrics": {"N": 76.7, "P": 21.0, "MB": 0.88},
    },
    "graph_cut_volumetric": {
        "photo": {"N": 36.3, "P": 9.14},
        "cut": {"N": 390.8, "MB": 0.62},
    },
    # The cut stage holds each pass's consistency, its graph and the Boykov-Kolmogorov engine.
    "graph_cut_height_field": {
        "cut": {"L": 1021.4, "P": 1.93},
    },
}
# A GPU run: not yet measured, so the CPU's figures stand in for both sides.
GPU_HOST = CPU
GPU_DEVICE = CPU


def terms(plan: RunPlan, fill: float, layout_shape=None) -> dict:
    """The terms of a run of ``plan`` whose visual hull fills ``fill`` of the grid."""
    nx, ny, nz = plan.grid.shape
    n = float(plan.num_voxels)
    fill = min(max(float(fill), 0.0), 1.0)
    layout = 0.0 if layout_shape is None else float(layout_shape[0]) * layout_shape[1] * layout_shape[2]
    return {"N": n, "D": fill * n, "VD": plan.num_views * fill * n, "P": float(plan.num_pixels),
            "F": 5.0 * fill ** (2.0 / 3.0) * (nx * ny + ny * nz + nx * nz), "L": layout, "MB": 1e6}


def stages(model: str, plan: RunPlan, fill: float, layout_shape=None) -> StageMemory:
    """Bytes per stage of ``model`` (a key of the tables) for a run of ``plan``."""
    return stages_of_terms(model, terms(plan, fill, layout_shape))


def stages_of_terms(model: str, t: dict) -> StageMemory:
    """Bytes per stage of ``model`` for the terms ``t`` of :func:`terms`."""
    out = StageMemory()

    def bytes_of(table, stage):
        return sum(c * t[name] for name, c in table[model].get(stage, {}).items())

    for stage in set(CPU[model]) | set(GPU_HOST[model]) | set(GPU_DEVICE[model]):
        out.add(stage, cpu=bytes_of(CPU, stage), gpu_host=bytes_of(GPU_HOST, stage),
                gpu_device=bytes_of(GPU_DEVICE, stage))
    return out
