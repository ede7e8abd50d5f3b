"""One entry point for every method: views in, a mesh with its report out.

:func:`plan_run` makes every check that needs no pixel (options, box and cameras, memory for this
method at this resolution), so the add-on can run it before it renders a camera;
:func:`reconstruct` runs it again on the views it is given, then the visual hull, the method, the
mesh, its colours and the metrics.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import decimate, diagnose, hull, mesh, metrics, pieces
from . import texture as texture_mod
from .device import cuda_devices, free_memory, is_out_of_memory, resolve_device
from .errors import EmptyResult, InputError
from .grid import _format_bytes, available_host_memory, make_grid
from .methods import MethodResult, RunContext, RunPlan, get_method, memory_model, methods
from .methods.base import MemoryEstimate
from .timing import StageClock, device_peak_bytes, host_peak_bytes
from .viewset import CameraSet, ViewSet

METHODS = tuple(methods())
HULL_STAGES = ("upload", "prepare", "carve", "download")
FINAL_STAGES = ("mesh", "colors", "metrics")
DECIMATE_STAGE = "decimate"  # between the mesh and its colours, when asked for
TEXTURE_STAGE = "texture"  # after the colours, when asked for
TRUTH_STAGE = "ground_truth"  # timed, but outside "total"


@dataclass
class Result:
    """A reconstruction: the voxel solution, its surface and what the run measured.

    ``surface_voxels`` (n, 3) int32 and ``voxel_colors`` (n, 3) float32: the coloured surface
    voxels, for methods that make them (Space Carving); None otherwise. ``uvs`` (n, 2) float32
    and ``texture`` (size, size, 3) float32 sRGB: the mesh's atlas and its image, when a texture
    was asked for (:mod:`volrecon.texture`; the vertices are then split along the atlas's seams).
    """

    occupancy: np.ndarray
    field: np.ndarray
    grid_to_world: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None
    report: dict
    surface_voxels: np.ndarray | None = None
    voxel_colors: np.ndarray | None = None
    uvs: np.ndarray | None = None
    texture: np.ndarray | None = None


@dataclass(frozen=True)
class Plan:
    """A run checked before any pixel is read: the method, its options, the grid, and what it
    will cost at most (an object that fills the box)."""

    method: object
    options: object
    run: RunPlan
    memory: MemoryEstimate

    @property
    def grid(self):
        return self.run.grid


def method_options(method, options=None, **keywords):
    """``method``'s Options: ``options`` as given, or built from ``keywords`` (InputError for
    unknown names or values out of range)."""
    m = get_method(method)
    if options is not None:
        if keywords:
            raise InputError(f"pass the options of {m.name} either as options=... or as keywords, not both "
                             f"(got both, and {', '.join(sorted(keywords))})")
        if not isinstance(options, m.Options):
            raise InputError(f"options for {m.name} must be {m.name}'s Options "
                             f"(vr.methods()[{m.name!r}].Options), got {type(options).__name__}")
        return options
    return m.Options.from_dict(keywords)


def memory_estimate(method, cameras: CameraSet, resolution: int, options=None, *, device_is_cuda: bool = False,
                    fill: float = 1.0) -> MemoryEstimate:
    """Bytes a run of ``method`` takes at its peak beyond its inputs, for these cameras at this
    resolution, when the visual hull fills ``fill`` of the box (1: the most it can cost)."""
    m = get_method(method)
    options = m.Options() if options is None else options
    grid = make_grid(cameras.box_to_world, resolution, check_memory=False)
    return _estimate(m, RunPlan(cameras=cameras, grid=grid), options, device_is_cuda, fill)


def _estimate(m, plan: RunPlan, options, device_is_cuda: bool, fill: float) -> MemoryEstimate:
    stages = memory_model.stages("pipeline", plan, fill).merge(m.memory(plan, options, fill=fill))
    return stages.estimate(device_is_cuda)


def plan_run(cameras: CameraSet, method="visual_hull", resolution: int = 128, options=None, *,
             memory_limit: int | None = None) -> Plan:
    """Every check of a run that needs no pixel, in the order a user fixes them.

    Parameters
    ----------
    cameras : CameraSet
        ``ViewSet.cameras``, or ``CameraSet.of(K, world_to_cam, image_sizes, bbox, names)`` before
        any photo is read.
    method : str
    resolution : int
    options : the method's Options, optional
    memory_limit : int, optional
        Bytes of host memory the run may take (default: what is available now).

    Raises
    ------
    InputError
        A camera inside the box, a box no camera sees, options the method refuses, or a grid
        this method cannot fit in memory (the message names the largest resolution that fits).
    """
    m = get_method(method)
    options = m.Options() if options is None else options
    hull.check_cameras_outside_box(cameras)
    grid = make_grid(cameras.box_to_world, resolution, check_memory=False)  # the method's own check follows
    plan = RunPlan(cameras=cameras, grid=grid)
    hull.check_box_in_view(cameras, grid)
    m.check(plan, options)
    limit = available_host_memory() if memory_limit is None else int(memory_limit)
    need = _estimate(m, plan, options, False, 1.0)
    if need.host > limit:
        raise InputError(_too_large(m, cameras, grid, resolution, options, need.host, limit))
    return Plan(method=m, options=options, run=plan, memory=need)


def _too_large(m, cameras, grid, resolution, options, need, limit) -> str:
    """The refusal of a grid too large for ``m``, naming the largest resolution that fits it."""
    def fits(r):
        g = make_grid(cameras.box_to_world, r, check_memory=False)
        return _estimate(m, RunPlan(cameras=cameras, grid=g), options, False, 1.0).host <= limit

    lo, hi = 1, int(resolution)  # fits(lo) is assumed, fits(hi) is false
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    offer = f"the largest resolution that fits {m.name} is {lo}" if lo >= 2 and fits(lo) else \
        "not even resolution 2 fits"
    shape = "x".join(map(str, grid.shape))
    return (f"{m.name} at resolution {resolution} needs a {shape} grid and up to {_format_bytes(need)} of memory "
            f"(for an object that fills the box), but only {_format_bytes(limit)} is available: lower the "
            f"resolution ({offer})")


def reconstruct(views: ViewSet, method: str = "visual_hull", resolution: int = 128, device: str = "auto",
                progress: Callable[[float, str], None] | None = None,
                cancel: Callable[[], bool] | None = None, *, options=None, colors: bool = True,
                metrics_views=None, memory_limit: int | None = None, keep_pieces: bool = False,
                faces: int | None = None, max_error_voxels: float | None = None, texture: int | None = None,
                **method_keywords) -> Result:
    """Reconstruct the object seen by ``views`` as a mesh.

    Parameters
    ----------
    views : ViewSet
    method : str
        A name in :func:`volrecon.methods`: "visual_hull", "convex", "space_carving" or "graph_cut".
    resolution : int
        Voxels along the longest box axis.
    device : str
        "auto", "cpu", "cuda" or "cuda:N".
    progress : callable(fraction, stage), optional
    cancel : callable() -> bool, optional
        Polled between stages; True raises :class:`~volrecon.Cancelled`.
    options : the method's ``Options``, optional
        ``vr.methods()[method].Options(...)``; each field is checked when it is made.
    colors : bool
        Colour the vertices from the photos (when the view set has photos).
    metrics_views : sequence of int, optional
        Views whose silhouette IoU enters the min/mean (default all), e.g. whole silhouettes only.
    memory_limit : int, optional
        Bytes the run may take (default: host memory available now).
    keep_pieces : bool
        Keep the result's pieces that fewer than half the views see (default: they are dropped;
        the report's ``pieces`` counts both).
    faces : int, optional
        Decimate the mesh to about this many faces (at most), before it is coloured and measured
        (:func:`volrecon.decimate.decimate`; the report's ``decimation`` gives the surface error
        against the full mesh in voxels).
    max_error_voxels : float, optional
        Instead of ``faces``: the fewest faces whose surface error's 95th percentile stays within
        this many voxels.
    texture : int, optional
        Bake a texture of this many texels a side (256-8192, a power of two) from the photos onto
        a UV atlas of the mesh (:mod:`volrecon.texture`): the result's ``uvs`` and ``texture``.
        Decimate first (``faces``): the atlas of a dense marching-cubes mesh takes long.
    **method_keywords
        The same options as keywords (``projection="iterative"``), built into the method's
        Options; unknown names are refused.

    Raises
    ------
    InputError
        Bad views, box, resolution, device, method or options.
    Cancelled
        ``cancel()`` returned True.
    """
    if not isinstance(views, ViewSet):
        raise InputError(f"views must be a volrecon.ViewSet, got {type(views).__name__}")
    m = get_method(method)
    options = method_options(m, options, **method_keywords)
    if m.needs_photos_for(options) and views.images is None:
        raise InputError(f"method {m.name!r} needs the views' photos: {m.why_photos}; this view set has masks only")
    plan = plan_run(views.cameras, m, resolution, options, memory_limit=memory_limit)
    if m.needs_silhouettes_for(views.cameras, options):
        hull.check_masks_not_all_full(views, m.name)
    dev, warnings = _device_for_run(device, m, plan)
    decimation = None
    if faces is not None or max_error_voxels is not None:
        decimation = {"target_faces": faces, "max_error_voxels": max_error_voxels}
        decimate.check_request(**decimation)
    if texture is not None:
        texture_mod.check_size(texture)
        texture_mod.check_photos(views)
    run = dict(views=views, plan=plan, progress=progress, cancel=cancel, colors=colors, metrics_views=metrics_views,
               keep_pieces=bool(keep_pieces), decimation=decimation, texture_size=texture)
    try:
        return _reconstruct_on(dev, warnings=warnings, **run)
    except RuntimeError as exc:
        if not (dev.is_cuda and is_out_of_memory(exc)):
            raise
        warnings = warnings + [f"{dev.description} ran out of memory mid-run ({exc}); ran again on the CPU"]
    return _reconstruct_on(resolve_device("cpu"), warnings=warnings, **run)


def _device_for_run(requested, m, plan: Plan):
    """The device a run takes, and what the user should be warned of: a missing GPU, or a run
    that would not fit in the GPU memory under the cap, sends the run to the CPU."""
    if isinstance(requested, str) and requested.strip().lower().startswith("cuda") and not cuda_devices():
        return resolve_device("cpu"), [f"device {requested!r} was asked for, but Warp finds no CUDA GPU here; "
                                       "ran on the CPU"]
    dev = resolve_device(requested)
    if not dev.is_cuda:
        return dev, []
    need, may_use = _estimate(m, plan.run, plan.options, True, 1.0).device, free_memory(dev)
    if need > may_use:
        return resolve_device("cpu"), [f"{m.name} on the {'x'.join(map(str, plan.grid.shape))} grid needs up to "
                                       f"{_format_bytes(need)} on the GPU but {_format_bytes(may_use)} of "
                                       f"{dev.description} may be used; ran on the CPU"]
    return dev, []


def _reconstruct_on(dev, *, views, plan: Plan, progress, cancel, colors, metrics_views, keep_pieces, decimation,
                    texture_size, warnings):
    """One whole run on ``dev``."""
    m, options, grid = plan.method, plan.options, plan.grid
    final = FINAL_STAGES if decimation is None else FINAL_STAGES[:1] + (DECIMATE_STAGE,) + FINAL_STAGES[1:]
    if texture_size is not None:
        final = final[:-1] + (TEXTURE_STAGE,) + final[-1:]
    clock = StageClock(dev, progress, cancel, plan=HULL_STAGES + tuple(m.stages) + final)
    solved = hull.visual_hull(views, grid, dev, clock)
    hull_occupied = bool(solved.occupancy.any())
    ctx = RunContext(views=views, grid=grid, device=dev, clock=clock, hull=solved, near_depth=solved.near_depth)
    result: MethodResult = m.run(ctx, options)
    occupancy, field, piece_report, depths = result.occupancy, result.field, None, None
    with clock.stage("mesh"):
        if result.surface is not None:  # an open surface, as the height-field passes make
            vertices, faces = result.surface
        else:
            occupancy, field, vertices, faces, depths, piece_report = _mesh_without_stray_pieces(
                views, grid, dev, occupancy, field, keep=keep_pieces, clock=clock)
    if len(faces) == 0:
        if not hull_occupied or m.name == "visual_hull":
            raise EmptyResult(f"the visual hull is empty: no voxel lies inside every view's silhouette; "
                              f"{diagnose.why_empty(views) or hull.disagreeing_view(views)}")
        raise InputError(f"the {m.name} result is empty although the visual hull is not: its photo-consistency "
                         "kept no voxel (check the photos, or loosen the method's threshold)")
    decimation_report = None
    if decimation is not None:
        with clock.stage(DECIMATE_STAGE):
            reduced = decimate.decimate(vertices, faces, voxel_size=grid.voxel_size, check_cancel=clock.check_cancel,
                                        **decimation)
            if len(reduced.faces) < len(faces):
                vertices, faces, depths = reduced.vertices, reduced.faces, None  # depths drawn again
            decimation_report = reduced.report
    with clock.stage("colors"):
        if depths is None:
            depths = mesh.depth_buffers(views, vertices, faces, dev, keep_on_device=True)
        depths, depth_flat = depths
        clock.check_cancel()
        vcolors = None
        if colors and result.colour_at is not None:
            vcolors = result.colour_at(vertices)
        elif colors:
            vcolors = mesh.vertex_colors(views, vertices, faces, depth_flat, dev,
                                         depth_tolerance=1.5 * grid.voxel_size)
    uvs = texture_image = texture_report = None
    if texture_size is not None:
        with clock.stage(TEXTURE_STAGE):
            atlas = texture_mod.uv_atlas(vertices, faces, size=texture_size)
            clock.check_cancel()
            texture_image, texture_report = texture_mod.bake(views, atlas, depth_flat, dev,
                                                             depth_tolerance=1.5 * grid.voxel_size, depth_maps=depths)
            vertices, faces, uvs = atlas.vertices, atlas.faces, atlas.uvs
            vcolors = None if vcolors is None else vcolors[atlas.source_vertex]
    with clock.stage("metrics"):
        # Counted where the depth was drawn on a GPU; numpy counts twice as fast as Warp on the CPU.
        report_metrics = metrics.surface_report(views, depths, metrics_views,
                                                on_device=(depth_flat, dev) if dev.is_cuda else None)
        if result.measure is not None:
            report_metrics.update(result.measure(vertices, faces, depths))
        per_view = report_metrics["silhouette_iou_per_view"]
        report_metrics["per_view"] = [{"camera": str(n), "silhouette_iou": x} for n, x in zip(views.names, per_view)]
        judged = np.ones(len(views))
        chosen = np.arange(len(views)) if metrics_views is None else np.asarray(metrics_views, int)
        judged[chosen] = np.asarray(per_view)[chosen]
        suspects = diagnose.suspect_views(views, judged)
    # Scenes with a known shape (the synthetic ones, benches) are compared with it apart: the
    # comparison is not what a user waits for, so "total" leaves it out.
    if views.ground_truth is not None or result.against_truth is not None:
        with clock.stage(TRUTH_STAGE):
            if views.ground_truth is not None:
                truth = views.ground_truth
                report_metrics["iou"] = metrics.occupancy_iou(occupancy, truth.occupancy(grid))
                report_metrics["chamfer_voxels"] = metrics.chamfer_voxels(vertices, faces, *truth.mesh(),
                                                                          grid.voxel_size)
            if result.against_truth is not None:
                report_metrics.update(result.against_truth(vertices, faces, depths))
    if suspects:
        warnings = list(warnings) + [diagnose.warning_of(suspects)]
    clock.check_cancel()
    clock.tell("done", 1.0)
    seconds = dict(clock.seconds)
    seconds["total"] = clock.total() - seconds.get(TRUTH_STAGE, 0.0)
    report = {
        "method": m.name,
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
        "pieces": piece_report,
        **result.report,
    }
    if decimation_report is not None:
        report["decimation"] = decimation_report
    if texture_report is not None:
        report["texture"] = texture_report
    if warnings:
        report["warnings"] = list(warnings)
    if suspects:
        report["suspect_views"] = [s.as_dict() for s in suspects]
    surface_voxels = voxel_colors = None
    if result.voxels is not None:
        surface_voxels, voxel_colors = result.voxels.indices, result.voxels.colors
    return Result(occupancy=occupancy, field=field, grid_to_world=grid.grid_to_world.copy(),
                  vertices=vertices, faces=faces, colors=vcolors, report=report, surface_voxels=surface_voxels,
                  voxel_colors=voxel_colors, uvs=uvs, texture=texture_image)


def _mesh_without_stray_pieces(views, grid, dev, occupancy, field, *, keep: bool, clock):
    """The result's mesh without the pieces fewer than half the views see and the specks (unless
    ``keep``): the occupancy, field, vertices and faces, the mesh's depth buffers (None without
    faces) and the pieces' report (None without faces).

    The specks go before the mesh is made: the views do not decide them, and dropping them from a
    finished mesh made it and drew it into every view twice (0.4 s of graph cut's 128^3 run on
    two CPU cores, sample:cup from 36 views of 1024x768, where 13 specks went). A speck touches
    no other piece, so the others' surfaces, and what the views see of them, are the same with
    its voxels still labelled. A cancel is looked for between the steps (each a fraction of the
    stage)."""
    on_device = dev if dev.is_cuda else None  # on the CPU scipy's label took half the kernels' time
    found = pieces.label_pieces(occupancy, device=on_device)
    specks = np.zeros(0, np.int64) if keep else pieces.speck_pieces(found)
    speck_voxels = 0
    if len(specks):
        occupancy, field, speck_voxels = _without(found, specks, occupancy, field)
    clock.check_cancel()
    vertices, faces = mesh.extract_surface(field, grid, device=dev)
    if len(faces) == 0:
        return occupancy, field, vertices, faces, None, None
    depths = mesh.depth_buffers(views, vertices, faces, dev, keep_on_device=True, closed=True)
    clock.check_cancel()
    found = pieces.views_seeing(found, grid, views, depths[1] if dev.is_cuda else depths[0],
                                tolerance=1.5 * grid.voxel_size, device=on_device)
    clock.check_cancel()
    # Specks left now only where every piece was one: the views chose the one kept.
    stray = pieces.pieces_to_drop(found, len(views), dropped=specks)
    report = {"count": found.count,
              "seen_by_fewer_than_half": int(len(pieces.stray_pieces(found, len(views), dropped=specks))),
              "specks": int(len(specks) + len(pieces.speck_pieces(found, dropped=specks))),
              "kept_all": keep, "dropped": int(len(specks)), "dropped_voxels": speck_voxels}
    if keep or len(stray) == 0:
        return occupancy, field, vertices, faces, depths, report
    # After the specks, the arrays are this stage's own copies already.
    occupancy, field, gone = _without(found, stray, occupancy, field, in_place=bool(len(specks)))
    vertices, faces = mesh.extract_surface(field, grid, device=dev)
    report.update(dropped=report["dropped"] + int(len(stray)), dropped_voxels=speck_voxels + gone)
    return occupancy, field, vertices, faces, mesh.depth_buffers(views, vertices, faces, dev, keep_on_device=True,
                                                                 closed=True, reuse=depths[1]), report


# Dropped pieces whose boxes hold at most this share of the grid are cleared box by box; more,
# by one table read per voxel (np.isin passes over the labels once per dropped piece: 0.2 s at
# 256^3 for ten pieces, against 0.04 s).
BOXED_SHARE = 1 / 8


def _without(found, drop, occupancy, field, *, in_place: bool = False):
    """The occupancy and field without the pieces labelled ``drop`` (their field outside), and
    the voxels dropped: copies, or with ``in_place`` the arrays given (copies made here before).
    Pieces are cleared within their boxes where those are small: passes over every voxel (a
    table read, the labels numbered again) added 0.44 s to the mesh stage of Space Carving at
    368^3 on an H200."""
    if not in_place:
        occupancy, field = np.array(occupancy, bool), np.array(field, np.float32)
    boxes = [pieces.box_of(found, int(label)) for label in drop]
    if sum(np.prod([s.stop - s.start for s in box]) for box in boxes) <= BOXED_SHARE * occupancy.size:
        parts = [(box, found.labels[box] == label) for box, label in zip(boxes, drop)]
    else:
        table = np.zeros(found.count + 1, bool)
        table[drop] = True
        parts = [((slice(None),) * 3, table[found.labels])]
    dropped = 0
    for box, gone in parts:
        occupancy[box] &= ~gone
        field[box] = np.where(gone, np.maximum(field[box], np.float32(0.5)), field[box])
        dropped += int(np.count_nonzero(gone))
    return occupancy, field, dropped
