"""One entry point for every method: views in, a mesh with its report out."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from . import carving, convex, graphcut, hull, mesh, metrics, photo
from .device import cuda_devices, free_memory, is_out_of_memory, resolve_device
from .errors import InputError
from .grid import BYTES_PER_VOXEL, make_grid
from .timing import StageClock, device_peak_bytes, host_peak_bytes
from .viewset import ViewSet

METHODS = ("visual_hull", "convex", "space_carving", "graph_cut")
PLANNED_METHODS = ()
STAGES = ("upload", "prepare", "carve", "download", "mesh", "colors", "metrics")
CONVEX_STAGES = ("upload", "prepare", "carve", "download", "coarse", "photo", "constraints", "optimize", "mesh",
                 "colors", "metrics")
CARVING_STAGES = ("upload", "prepare", "carve", "download", "sweeps", "mesh", "colors", "metrics")
GRAPHCUT_STAGES = ("upload", "prepare", "carve", "download", "photo", "cut", "mesh", "colors", "metrics")
COARSEST_RESOLUTION = 16  # no coarse-to-fine level is solved on fewer voxels along the box
# reconstruct(..., method="convex") options: which dataclass field each one sets.
PHOTO_OPTION_NAMES = {"patch_radius": "patch_radius", "neighbours": "neighbours", "photo_mu": "mu",
                      "ncc_threshold": "ncc_threshold", "ray_stride": "ray_stride",
                      "min_angle_deg": "min_angle_deg", "max_angle_deg": "max_angle_deg",
                      "spread_voxels": "spread_voxels", "patch_voxels": "patch_voxels"}
CONVEX_OPTION_NAMES = {f: f for f in convex.ConvexOptions.__dataclass_fields__}
CARVING_OPTION_NAMES = tuple(carving.CarvingOptions.__dataclass_fields__)
GRAPHCUT_OPTION_NAMES = tuple(graphcut.GraphCutOptions.__dataclass_fields__)


def _method_options(method: str, options: dict):
    """Split ``reconstruct``'s method options into the photo and convex settings (and rho), or
    the carving settings."""
    if method == "space_carving":
        unknown = set(options) - set(CARVING_OPTION_NAMES)
        if unknown:
            raise InputError(f"unknown option(s) for space_carving: {', '.join(sorted(unknown))}; "
                             f"known: {', '.join(CARVING_OPTION_NAMES)}")
        return None, carving.CarvingOptions(**options).validated(), None
    if method == "graph_cut":
        unknown = set(options) - set(GRAPHCUT_OPTION_NAMES)
        if unknown:
            raise InputError(f"unknown option(s) for graph_cut: {', '.join(sorted(unknown))}; "
                             f"known: {', '.join(GRAPHCUT_OPTION_NAMES)}")
        opts = dict(options)
        if opts.get("reference_cameras") is not None:
            opts["reference_cameras"] = tuple(int(c) for c in opts["reference_cameras"])
        return None, graphcut.GraphCutOptions(**opts).validated(), None
    if method != "convex":
        if options:
            raise InputError(f"unknown option(s) for {method}: {', '.join(sorted(options))}")
        return None, None, None
    options = dict(options)
    rho = options.pop("rho", None)
    unknown = set(options) - set(PHOTO_OPTION_NAMES) - set(CONVEX_OPTION_NAMES)
    if unknown:
        known = ", ".join(sorted(set(PHOTO_OPTION_NAMES) | set(CONVEX_OPTION_NAMES) | {"rho"}))
        raise InputError(f"unknown option(s) for convex: {', '.join(sorted(unknown))}; known: {known}")
    popts = photo.PhotoOptions(**{PHOTO_OPTION_NAMES[k]: v for k, v in options.items() if k in PHOTO_OPTION_NAMES})
    copts = convex.ConvexOptions(**{k: v for k, v in options.items() if k in CONVEX_OPTION_NAMES}).validated()
    return popts, copts, rho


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
        "visual_hull", "convex", "space_carving" or "graph_cut".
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
    **method_options
        For "convex": the fields of :class:`~volrecon.convex.ConvexOptions` (``projection``
        "euclidean" or "iterative", ``constraint_fraction``, ``max_iterations``, ...), the
        photo-consistency settings ``patch_radius``, ``patch_voxels``, ``neighbours``,
        ``photo_mu``, ``ncc_threshold``, ``ray_stride``, ``min_angle_deg``, ``max_angle_deg``, and
        ``rho``: a precomputed photo-consistency map on this grid (skips the photo stage and any
        coarse-to-fine level).
        For "space_carving": the fields of :class:`~volrecon.carving.CarvingOptions`
        (``consistency`` "std" or "chi2", ``threshold``, ``sigma0``, ``confidence``,
        ``min_cameras``, ``start`` "hull" or "box", ``max_rounds``).
        For "graph_cut": the fields of :class:`~volrecon.graphcut.GraphCutOptions`
        (``formulation`` "auto", "height_field" or "volumetric"; ``reference_cameras``,
        ``smoothing`` "convex" or "linear", ``smoothing_strength``, ``consistency_threshold``,
        ``max_passes``, ``volumetric_source`` "balloon" or "core", ``balloon``, ``engine``, ...).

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
    popts, copts, rho = _method_options(method, method_options)
    if method == "convex" and views.images is None and rho is None:
        raise InputError("method 'convex' needs the views' photos for its photo-consistency map; "
                         "this view set has masks only")
    if method == "graph_cut" and views.images is None:
        raise InputError("method 'graph_cut' needs the views' photos: its surface runs where their colours "
                         "agree; this view set has masks only")
    if method == "space_carving" and views.images is None:
        raise InputError("method 'space_carving' needs the views' photos: it keeps the voxels whose colours "
                         "agree; this view set has masks only")
    hull.check_cameras_outside_box(views)
    grid = make_grid(views.box_to_world, resolution, memory_limit=memory_limit)
    dev, warnings = _device_for_run(device, grid)
    run = dict(views=views, method=method, grid=grid, progress=progress, cancel=cancel, colors=colors,
               metrics_views=metrics_views, popts=popts, copts=copts, rho=rho)
    try:
        return _reconstruct_on(dev, warnings=warnings, **run)
    except RuntimeError as exc:
        if not (dev.is_cuda and is_out_of_memory(exc)):
            raise
        warnings = warnings + [f"{dev.description} ran out of memory mid-run ({exc}); ran again on the CPU"]
    return _reconstruct_on(resolve_device("cpu"), warnings=warnings, **run)


def _device_for_run(requested, grid):
    """The device a run takes, and what the user should be warned of: a missing GPU, or a grid
    that would not fit in the GPU memory under the cap, sends the run to the CPU."""
    if isinstance(requested, str) and requested.strip().lower().startswith("cuda") and not cuda_devices():
        return resolve_device("cpu"), [f"device {requested!r} was asked for, but Warp finds no CUDA GPU here; "
                                       "ran on the CPU"]
    dev = resolve_device(requested)
    if not dev.is_cuda:
        return dev, []
    need, may_use = grid.num_voxels * BYTES_PER_VOXEL, free_memory(dev)
    if need > may_use:
        from .grid import _format_bytes

        return resolve_device("cpu"), [f"the {'x'.join(map(str, grid.shape))} grid needs about {_format_bytes(need)} "
                                       f"but {_format_bytes(may_use)} of {dev.description} may be used; "
                                       "ran on the CPU"]
    return dev, []


def _reconstruct_on(dev, *, views, method, grid, progress, cancel, colors, metrics_views, popts, copts, rho,
                    warnings):
    """One whole run on ``dev``."""
    plan = {"convex": CONVEX_STAGES, "space_carving": CARVING_STAGES, "graph_cut": GRAPHCUT_STAGES}.get(method, STAGES)
    clock = StageClock(dev, progress, cancel, plan=plan)

    solved = hull.visual_hull(views, grid, dev, clock)
    hull_occupied = bool(solved.occupancy.any())
    extra = {"hull": solved.stats}
    voxels = surface = None
    if method == "convex":
        solved, extra, _ = _convex(views, grid, dev, clock, solved, popts, copts, rho)
    elif method == "space_carving":
        solved, extra, voxels = _space_carving(views, grid, dev, clock, solved, copts)
    elif method == "graph_cut":
        solved, extra, surface = _graph_cut(views, grid, dev, clock, solved, copts)
    with clock.stage("mesh"):
        if surface is not None:  # the open surface of the height-field passes
            vertices, faces = surface
        else:
            vertices, faces = mesh.extract_surface(solved.field, grid)
    if len(faces) == 0:
        if not hull_occupied or method == "visual_hull":
            raise InputError(f"the visual hull is empty: no voxel lies inside every view's silhouette; "
                             f"{hull.disagreeing_view(views)}")
        raise InputError(f"the {method} result is empty although the visual hull is not: its photo-consistency "
                         "kept no voxel (check the photos, or loosen the method's threshold)")
    with clock.stage("colors"):
        depths, depth_flat = mesh.depth_buffers(views, vertices, faces, dev, keep_on_device=True)
        vcolors = None
        if colors and voxels is not None:
            vcolors = carving.colours_at(vertices, grid, voxels)
        elif colors:
            vcolors = mesh.vertex_colors(views, vertices, faces, depth_flat, dev,
                                         depth_tolerance=1.5 * grid.voxel_size)
    with clock.stage("metrics"):
        report_metrics = metrics.surface_report(views, depths, metrics_views)
        if views.ground_truth is not None:
            truth = views.ground_truth
            report_metrics["iou"] = metrics.occupancy_iou(solved.occupancy, truth.occupancy(grid))
            report_metrics["chamfer_voxels"] = metrics.chamfer_voxels(vertices, faces, *truth.mesh(), grid.voxel_size)
        if extra.get("flow", {}).get("formulation") == "height_field":
            report_metrics.update(metrics.reference_depth_error(views, extra["flow"]["reference_cameras"][0],
                                                                vertices, faces, dev))
        if voxels is not None:
            report_metrics.update(metrics.reprojection_colour_error(
                views, depths, lambda points: carving.colours_at(points, grid, voxels), step=0.5 * grid.voxel_size))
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
        **extra,
    }
    if warnings:
        report["warnings"] = list(warnings)
    result = Result(occupancy=solved.occupancy, field=solved.field, grid_to_world=grid.grid_to_world.copy(),
                    vertices=vertices, faces=faces, colors=vcolors, report=report)
    if voxels is not None:
        result.surface_voxels = carving.surface_voxels(voxels.occupancy).astype(np.int32)
        means = voxels.colours()
        idx = result.surface_voxels
        result.voxel_colors = means[idx[:, 0], idx[:, 1], idx[:, 2]]
    return result


def _space_carving(views, grid, dev, clock, hull_field, options):
    """Space Carving from the visual hull (or the whole box): the photo hull and its colours."""
    start = hull_field.occupancy if options.start == "hull" else np.ones(grid.shape, bool)
    start_progress = len([s for s in clock.plan if s in clock.seconds]) / max(len(clock.plan), 1)
    with clock.stage("sweeps"):
        voxels = carving.carve(views, grid, start, dev, options=options, clock=clock,
                               progress_span=(start_progress, start_progress + 1.0 / max(len(clock.plan), 1)))
    field_ = carving.surface_field(voxels.occupancy, hull_field.field if options.start == "hull" else None)
    solved = hull.HullField(field=field_, occupancy=voxels.occupancy, stats={})
    return solved, {"hull": hull_field.stats, "carved": voxels.report}, voxels


def _graph_cut(views, grid, dev, clock, hull_field, options):
    """Graph cut: the height-field passes of section IV when a plane separates the cameras from
    the box (or when asked), else the volumetric graph around the visual hull."""
    formulation = options.formulation
    if formulation == "auto":
        frame = graphcut.separating_frame(views, options.reference_cameras)
        formulation = "volumetric" if frame is None else "height_field"
    if formulation == "volumetric":
        near = hull.check_box_in_view(views, grid)
        with clock.stage("photo"):
            pm = photo.photo_consistency(views, grid, hull_field.occupancy, dev, near)
        with clock.stage("cut"):
            occupancy, report = graphcut.volumetric_cut(pm.rho, hull_field.occupancy, options=options, device=dev,
                                                        clock=clock)
        field_ = carving.surface_field(occupancy, hull_field.field)
        solved = hull.HullField(field=field_, occupancy=occupancy, stats={})
        return solved, {"hull": hull_field.stats, "flow": report, "photo": pm.stats}, None
    with clock.stage("cut"):  # the consistency of each pass is part of it
        layout = graphcut.surface_layout(views, max(grid.shape), reference=options.reference_cameras)
        passes = graphcut.height_field_surfaces(views, layout, dev, options=options, clock=clock)
    if not passes:
        raise InputError("graph_cut found no photo-consistent surface: no voxel's colours agree below "
                         f"consistency_threshold={options.consistency_threshold} in {options.min_views}+ views")
    occupancy = graphcut.occupancy_behind(grid, layout, passes)
    solved = hull.HullField(field=np.where(occupancy, np.float32(-0.5), np.float32(0.5)), occupancy=occupancy,
                            stats={})
    vertices, faces, base = [], [], 0
    for p in passes:
        vertices.append(p.vertices)
        faces.append(p.faces + base)
        base += len(p.vertices)
    report = {"formulation": "height_field", "reference_cameras": list(layout.reference_cameras),
              "layout": list(layout.shape), "smoothing": options.smoothing, "passes": [p.report for p in passes]}
    surface = (np.concatenate(vertices).astype(np.float32), np.concatenate(faces).astype(np.int32))
    return solved, {"hull": hull_field.stats, "flow": report}, surface


def _convex(views, grid, dev, clock, hull_field, popts, copts, rho):
    """The convex fusion on top of the visual hull: photo-consistency, constraints, optimisation."""
    near = hull.check_box_in_view(views, grid)
    start, coarse = None, None
    if copts.coarse_levels > 0 and rho is None and max(grid.shape) // 2 >= COARSEST_RESOLUTION:
        with clock.stage("coarse"):
            start, coarse = _coarse_start(views, grid, dev, clock, popts, copts)
    photo_stats = None
    if rho is None:
        with clock.stage("photo"):
            pm = photo.photo_consistency(views, grid, hull_field.occupancy, dev, near, options=popts)
        rho, photo_stats = pm.rho, pm.stats
    else:
        rho = np.asarray(rho, dtype=np.float32)
        if rho.shape != tuple(grid.shape):
            raise InputError(f"rho has shape {rho.shape} but resolution {max(grid.shape)} gives a "
                             f"{'x'.join(map(str, grid.shape))} grid")
        if not np.all((rho > 0) & (rho <= 1)):
            raise InputError("rho must lie in (0, 1] everywhere")
    with clock.stage("constraints"):
        cons = convex.build_constraints(views, grid, hull_field.occupancy, dev, near, options=copts)
    start_progress = len([s for s in clock.plan if s in clock.seconds]) / max(len(clock.plan), 1)
    with clock.stage("optimize"):
        sol = convex.solve(cons, rho, options=copts, start=start, clock=clock,
                           progress_span=(start_progress, start_progress + 1.0 / max(len(clock.plan), 1)))
    solved = hull.HullField(field=sol.field, occupancy=sol.occupancy, stats={})
    report = dict(sol.report, coarse=coarse)
    return solved, {"hull": hull_field.stats, "energy": report, "photo": photo_stats}, sol


def _coarse_start(views, grid, dev, clock, popts, copts):
    """The same problem solved on a grid half as fine, read at ``grid``'s voxels, and its report."""
    coarse_grid = make_grid(views.box_to_world, max(grid.shape) // 2)
    inner = StageClock(dev, None, clock.cancel, plan=())  # its stages time into "coarse"
    coarse_hull = hull.visual_hull(views, coarse_grid, dev, inner)
    _, extra, sol = _convex(views, coarse_grid, dev, inner, coarse_hull, popts,
                            replace(copts, coarse_levels=copts.coarse_levels - 1), None)
    energy = extra["energy"]
    summary = {"grid": list(coarse_grid.shape), "iterations": energy["iterations"], "gap": energy["gap"],
               "coarse": energy["coarse"]}
    return convex.resample(sol.u, coarse_grid, grid, dev), summary
