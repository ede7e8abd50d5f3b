"""What a run costs in memory: per stage, bytes above what the process held when the run began.

Each stage's peak is a sum of terms that its arrays scale with:

- ``N``: voxels of the grid; ``D``: voxels of the visual hull (``fill`` of N; 1 for an object
  that fills the box, the most a run can cost, which is what is checked before any pixel);
- ``P``: pixels of all views; ``V D``: a per-view array over the hull (convex's constraint rays);
- ``F``: faces of the mesh, estimated as 5 fill^(2/3) times the grid's three face areas (the
  visual hulls of bench/memory.py's scenes: within 25 % of the faces marching cubes gave);
- ``L``: voxels of the height-field layout (graph cut).

The coefficients (bytes per term) were measured, not derived: ``bench/memory.py`` ran whole runs
on this project's 2-core CPU (glibc returning large blocks at once, the peak reset at every
stage) on 20 scenes of 12-32 views of 160x120-400x300 at 40^3-192^3, and each stage's peak was
fitted with non-negative least squares on its relative error (stage fits within 11 %, but for
the hull's carve stage on one pixel-heavy 64^3 scene, where it is far below the run's peak). The
GPU's share has not been measured yet: on a GPU the device estimate is the host model's.
"""

from __future__ import annotations

from .base import RunPlan, StageMemory


def terms(plan: RunPlan, fill: float) -> dict:
    nx, ny, nz = plan.grid.shape
    n = float(plan.num_voxels)
    fill = min(max(float(fill), 0.0), 1.0)
    return {"N": n, "D": fill * n, "VD": plan.num_views * fill * n, "P": float(plan.num_pixels),
            "F": 5.0 * fill ** (2.0 / 3.0) * (nx * ny + ny * nz + nx * nz), "MB": 1e6}


def _stages(t: dict, table: dict) -> StageMemory:
    """Bytes per stage from ``{stage: {term: bytes per unit}}``, on the host and (unmeasured) GPU."""
    out = StageMemory()
    for stage, coefficients in table.items():
        b = sum(c * t[name] for name, c in coefficients.items())
        out.add(stage, host=b, device=b)
    return out


# Visual hull and what every run shares: the hull's grid, the mesh, its colours and the metrics.
PIPELINE = {
    "carve": {"N": 4.17, "P": 2.63, "F": 43.8},
    "mesh": {"N": 8.79, "P": 0.96, "F": 213.3, "MB": 1.14},
    "colors": {"N": 9.13, "P": 27.4, "F": 52.0},
    "metrics": {"N": 4.39, "P": 17.1, "F": 45.1, "MB": 0.55},
}
CONVEX = {
    "photo": {"N": 11.41, "D": 47.97, "P": 11.35},
    "constraints": {"N": 10.22, "D": 59.92, "VD": 3.76, "P": 1.5},
    "optimize": {"N": 25.42, "D": 91.07, "VD": 3.78, "P": 1.71},
    "colors": {"D": 53.94, "P": 28.0, "F": 20.1},
}
# The carved voxels' colour sums live on until the mesh is coloured from them.
SPACE_CARVING = {
    "sweeps": {"N": 61.5, "P": 17.7},
    "mesh": {"N": 76.9, "P": 13.6, "MB": 1.41},
    "colors": {"N": 79.3, "P": 17.1, "MB": 0.89},
    "metrics": {"N": 76.7, "P": 21.0, "MB": 0.88},
}
GRAPH_CUT_VOLUMETRIC = {
    "photo": {"N": 36.3, "P": 9.14},
    "cut": {"N": 390.8, "MB": 0.62},
}
GRAPH_CUT_HEIGHT_FIELD_PER_LAYOUT_VOXEL = 1021.4  # the cut stage: consistency, the graph and BK
GRAPH_CUT_HEIGHT_FIELD_PER_PIXEL = 1.93


def pipeline_memory(plan: RunPlan, fill: float) -> StageMemory:
    return _stages(terms(plan, fill), PIPELINE)


def convex_memory(plan: RunPlan, options, fill: float) -> StageMemory:
    return _stages(terms(plan, fill), CONVEX)


def space_carving_memory(plan: RunPlan, options, fill: float) -> StageMemory:
    return _stages(terms(plan, fill), SPACE_CARVING)


def graph_cut_memory(plan: RunPlan, options, fill: float, layout_shape) -> StageMemory:
    t = terms(plan, fill)
    if layout_shape is None:
        return _stages(t, GRAPH_CUT_VOLUMETRIC)
    layout = float(layout_shape[0]) * layout_shape[1] * layout_shape[2]
    b = GRAPH_CUT_HEIGHT_FIELD_PER_LAYOUT_VOXEL * layout + GRAPH_CUT_HEIGHT_FIELD_PER_PIXEL * t["P"]
    return StageMemory().add("cut", host=b, device=b)
