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

# CPU: this project's 2-core machine, bench/memory.py's FIT_CASES on the tree of issue 17 (the
# views' masks and photos in one buffer each, read in place; the comparison with a known shape
# outside the run).
CPU = {
    "pipeline": {
        "carve": {"N": 2.329, "P": 1.528, "F": 88.445},
        "colors": {"N": 4.789, "P": 4.216, "F": 177.826, "MB": 0.233},
        "mesh": {"N": 15.409, "P": 3.772, "F": 63.852, "MB": 1.775},
        "metrics": {"N": 4.956, "P": 4.393, "F": 31.095},
    },
    "convex": {
        "carve": {"N": 16.454, "P": 0.435, "MB": 0.204},
        "colors": {"N": 1.363, "D": 64.79, "VD": 0.123, "P": 3.856, "MB": 1.704},
        "constraints": {"N": 13.154, "D": 75.845, "VD": 4.396, "P": 0.363},
        "mesh": {"N": 3.202, "D": 36.214, "P": 3.293, "F": 138.631},
        "metrics": {"D": 28.658, "VD": 0.223, "P": 3.924, "MB": 1.033},
        "optimize": {"N": 39.539, "D": 97.237, "VD": 4.362, "P": 0.565},
        "photo": {"D": 130.351, "VD": 3.007, "P": 9.448},
    },
    # The carved voxels' colour sums live on until the mesh is coloured from them; the photo stage
    # runs with free_space_views only.
    "space_carving": {
        "carve": {"N": 13.782, "P": 1.437, "MB": 0.399},
        "colors": {"N": 75.302, "P": 3.696, "MB": 0.833},
        "mesh": {"N": 113.886, "P": 4.0, "MB": 1.171},
        "metrics": {"N": 45.692, "P": 8.725, "MB": 1.344},
        "photo": {"N": 77.08, "P": 10.606},
        "sweeps": {"N": 89.462, "P": 0.139},
    },
    # Refitted after BK came to cut the hull's nodes alone (f7805ee) and the photo stage to read
    # its photos in place (ee99cf6): bench/results/memory_fit_graph_cut-cpu-ee99cf6.json.
    "graph_cut_volumetric": {
        "cut": {"N": 76.924, "D": 415.552, "P": 3.395},
        "photo": {"D": 164.397, "P": 13.588, "MB": 1.608},
    },
    # The cut stage holds each pass's consistency, its graph and the Boykov-Kolmogorov engine.
    "graph_cut_height_field": {
        "cut": {"L": 961.867},
    },
}
# A GPU run: an NVIDIA H200, bench/memory.py's FIT_CASES on the tree after 451dddf (the photo
# stage scoring both patch planes, Space Carving's photo stage); bench/results/memory-H200-699b752.json.
GPU_HOST = {
    "pipeline": {
        "carve": {"N": 0.034, "MB": 0.101},
        "colors": {"N": 9.421, "P": 15.547, "F": 36.202},
        "mesh": {"N": 16.776, "P": 4.322, "F": 39.411, "MB": 1.481},
        "metrics": {"N": 6.051, "P": 4.343, "F": 6.096, "MB": 1.968},
    },
    "convex": {
        "carve": {"MB": 0.013},
        "colors": {"D": 40.17, "P": 15.386, "MB": 0.316},
        "constraints": {"N": 10.371, "D": 59.965, "VD": 0.085, "P": 0.31},
        "mesh": {"D": 25.793, "P": 3.449, "F": 160.26},
        "metrics": {"N": 2.971, "D": 3.88, "VD": 0.696, "P": 3.564, "MB": 1.891},
        "optimize": {"N": 35.472, "D": 38.488, "VD": 0.098, "P": 0.309},
        "photo": {"N": 43.693, "D": 9.52, "VD": 2.107, "P": 5.776},
    },
    "space_carving": {
        "carve": {"P": 0.061, "MB": 0.013},
        "colors": {"N": 100.181, "P": 0.897, "MB": 6.153},
        "mesh": {"N": 121.991, "P": 1.211, "MB": 6.444},
        "metrics": {"N": 90.132, "P": 5.583, "MB": 5.137},
        "photo": {"N": 65.023, "P": 5.067, "MB": 1.982},
        "sweeps": {"N": 72.572, "MB": 4.858},
    },
    "graph_cut_volumetric": {
        "cut": {"N": 138.339, "D": 44.634, "P": 1.324},
        "photo": {"N": 56.483, "P": 3.248},
    },
    "graph_cut_height_field": {
        "cut": {"L": 421.633},
    },
}
GPU_DEVICE = {
    "pipeline": {
        "carve": {"N": 4.452, "P": 2.635, "F": 36.636},
        "colors": {"N": 0.011, "P": 17.04, "F": 17.267},
        "mesh": {"N": 0.152, "P": 5.52, "F": 12.576, "MB": 0.019},
        "metrics": {"P": 17.001, "F": 0.0, "MB": 0.001},
    },
    "convex": {
        "carve": {"N": 0.817, "D": 21.788, "VD": 0.537, "P": 1.194},
        "colors": {"N": 0.404, "D": 0.29, "P": 17.012, "F": 12.153, "MB": 0.022},
        "constraints": {"N": 1.755, "D": 25.251, "VD": 4.036, "P": 1.115},
        "mesh": {"N": 0.4, "D": 0.226, "P": 5.012, "F": 12.435, "MB": 0.02},
        "metrics": {"N": 0.0, "P": 17.001, "MB": 0.001},
        "optimize": {"N": 11.74, "D": 55.487, "VD": 4.059, "P": 1.253},
        "photo": {"N": 8.508, "D": 48.964, "VD": 0.438, "P": 5.168},
    },
    "space_carving": {
        "carve": {"N": 11.798, "P": 2.013},
        "colors": {"N": 0.0, "P": 17.002, "MB": 0.001},
        "mesh": {"N": 5.177, "P": 21.006, "MB": 0.096},
        "metrics": {"N": 0.0, "P": 17.002, "MB": 0.001},
        "photo": {"N": 32.574, "P": 5.404},
        "sweeps": {"N": 34.016, "P": 14.002, "MB": 0.002},
    },
    "graph_cut_volumetric": {
        "cut": {"N": 72.0, "P": 1.002, "MB": 0.001},
        "photo": {"N": 29.195, "D": 6.155, "P": 4.992},
    },
    "graph_cut_height_field": {
        "cut": {"L": 265.517, "P": 11.086},
    },
}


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
