"""One entry point for every method: views in, a mesh with its report out."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import hull, mesh, metrics
from .device import resolve_device
from .errors import InputError
from .grid import make_grid
from .timing import StageClock, device_peak_bytes, host_peak_bytes
from .viewset import ViewSet

METHODS = ("visual_hull",)
PLANNED_METHODS = ("space_carving", "graph_cut", "convex")
STAGES = ("upload", "prepare", "carve", "download", "mesh", "colors", "metrics")


@dataclass
class Result:
    """A reconstruction: the voxel solution, its surface and what the run measured."""

    occupancy: np.ndarray
    field: np.ndarray
    grid_to_world: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None
    report: dict = field(default_factory=dict)


def reconstruct(views: ViewSet, method: str = "visual_hull", resolution: int = 128, device: str = "auto",
                progress: Callable[[float, str], None] | None = None,
                cancel: Callable[[], bool] | None = None, *, colors: bool = True,
                metrics_views=None, memory_limit: int | None = None, **method_options) -> Result:
    """Reconstruct the object seen by ``views`` as a mesh.

    Parameters
    ----------
    views : ViewSet
    method : str
        "visual_hull" (the others are announced in :data:`PLANNED_METHODS`).
    resolution : int
        Voxels along the longest box axis.
    device : str
        "auto", "cpu", "cuda" or "cuda:N".
    progress : callable(fraction, stage), optional
    cancel : callable() -> bool, optional
        Polled between stages; True raises :class:`~volrecon.Cancelled`.
    colors : bool
        Colour the vertices from the photos (when the view set has photos).
    metrics_views : sequence of int, optional
        Views whose silhouette IoU enters the min/mean (default all), e.g. whole silhouettes only.
    memory_limit : int, optional
        Bytes the grid may take (default: host memory available now).

    Raises
    ------
    InputError
        Bad views, box, resolution, device or method.
    Cancelled
        ``cancel()`` returned True.
    """
    if not isinstance(views, ViewSet):
        raise InputError(f"views must be a volrecon.ViewSet, got {type(views).__name__}")
    if method in PLANNED_METHODS:
        raise InputError(f"method {method!r} is not built yet; available: {', '.join(METHODS)}")
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if method_options:
        raise InputError(f"unknown option(s) for {method}: {', '.join(sorted(method_options))}")
    dev = resolve_device(device)
    grid = make_grid(views.box_to_world, resolution, memory_limit=memory_limit)
    clock = StageClock(dev, progress, cancel, plan=STAGES)

    solved = hull.visual_hull(views, grid, dev, clock)
    with clock.stage("mesh"):
        vertices, faces = mesh.extract_surface(solved.field, grid)
    if len(faces) == 0:
        raise InputError("the visual hull is empty: no voxel lies inside every view's silhouette "
                         "(check that the box holds the object and the masks are not inverted)")
    with clock.stage("colors"):
        depths, depth_flat = mesh.depth_buffers(views, vertices, faces, dev, keep_on_device=True)
        vcolors = None
        if colors:
            vcolors = mesh.vertex_colors(views, vertices, faces, depth_flat, dev,
                                         depth_tolerance=1.5 * grid.voxel_size)
    with clock.stage("metrics"):
        report_metrics = metrics.surface_report(views, depths, metrics_views)
        if views.ground_truth is not None:
            truth = views.ground_truth
            report_metrics["iou"] = metrics.occupancy_iou(solved.occupancy, truth.occupancy(grid))
            report_metrics["chamfer_voxels"] = metrics.chamfer_voxels(vertices, faces, *truth.mesh(), grid.voxel_size)
    clock.check_cancel()
    clock.tell("done", 1.0)
    seconds = dict(clock.seconds)
    seconds["total"] = clock.total()
    report = {
        "method": method,
        "device": dev.description,
        "grid": list(grid.shape),
        "voxel_size": grid.voxel_size,
        "views": len(views),
        "image_sizes": views.image_sizes,
        "seconds": seconds,
        "peak_memory_bytes": {"host": host_peak_bytes(), "device": device_peak_bytes(dev)},
        "mesh": {"vertices": int(len(vertices)), "faces": int(len(faces))},
        "metrics": report_metrics,
        "hull": solved.stats,
    }
    return Result(occupancy=solved.occupancy, field=solved.field, grid_to_world=grid.grid_to_world.copy(),
                  vertices=vertices, faces=faces, colors=vcolors, report=report)
