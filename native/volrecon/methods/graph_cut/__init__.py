"""Graph-cut surface reconstruction (Paris, Sillion & Quan 2006): the globally minimal surface by an
exact min-cut. Height-field passes (section IV) when a plane separates the cameras from the box,
else a volumetric graph around the visual hull; the section III graphs live in
:mod:`.surface_graph`, the max-flow engines in :mod:`.maxflow`."""

from __future__ import annotations

import numpy as np

from ...errors import InputError
from ...mesh import surface_field
from ...metrics import reference_depth_error
from ...photo import photo_consistency
from .. import memory_model
from ..base import Method, MethodResult, RunContext, RunPlan, StageMemory
from .height_field import (GraphCutOptions, height_field_surfaces, occupancy_behind, separating_frame,
                           surface_layout)
from .volumetric import volumetric_cut


def formulation_for(cameras, options: GraphCutOptions) -> str:
    """The formulation a run takes: as asked, or by where the cameras are (pixel-free)."""
    if options.formulation != "auto":
        return options.formulation
    return "volumetric" if separating_frame(cameras, options.reference_cameras) is None else "height_field"


class GraphCut(Method):
    name = "graph_cut"
    label = "Graph Cut"
    description = ("Globally minimal surface by an exact min-cut (Paris, Sillion & Quan): for cameras on one side "
                   "(a wall, a face, a short sweep), or around the object through a volumetric graph")
    Options = GraphCutOptions
    why_photos = "its surface runs where their colours agree"
    stages = ("photo", "cut")

    def check(self, plan: RunPlan, options) -> None:
        if options.reference_cameras is not None and max(options.reference_cameras) >= plan.num_views:
            raise InputError(f"graph_cut option reference_cameras {list(options.reference_cameras)} names a view "
                             f"past the last of the {plan.num_views} views")

    def needs_silhouettes_for(self, cameras, options) -> bool:
        # The height field is found from the colours alone: a wall, a face, a terrain fill the views.
        return formulation_for(cameras, options) == "volumetric"

    def layout_shape(self, plan: RunPlan, options) -> tuple[int, int, int] | None:
        """The height-field layout's shape (None for the volumetric formulation)."""
        if formulation_for(plan.cameras, options) != "height_field":
            return None
        return surface_layout(plan.cameras, max(plan.grid.shape), reference=options.reference_cameras).shape

    def memory(self, plan: RunPlan, options, *, fill: float = 1.0) -> StageMemory:
        layout = self.layout_shape(plan, options)
        if layout is None:
            return memory_model.stages("graph_cut_volumetric", plan, fill)
        return memory_model.stages("graph_cut_height_field", plan, fill, layout)

    def run(self, ctx: RunContext, options) -> MethodResult:
        views, grid, dev, clock, hull = ctx.views, ctx.grid, ctx.device, ctx.clock, ctx.hull
        formulation = formulation_for(views, options)
        if formulation == "volumetric":
            with clock.stage("photo"):
                pm = photo_consistency(views, grid, hull.occupancy, dev, ctx.near_depth, check_cancel=clock.check_cancel)
            with clock.stage("cut"):
                occupancy, report = volumetric_cut(pm.rho, hull.occupancy, options=options, device=dev, clock=clock,
                                                   free=pm.free)
            return MethodResult(field=surface_field(occupancy, hull.field, device=dev), occupancy=occupancy,
                                report={"flow": report, "photo": pm.stats})
        with clock.stage("cut"):  # the consistency of each pass is part of it
            layout = surface_layout(views, max(grid.shape), reference=options.reference_cameras)
            passes = height_field_surfaces(views, layout, dev, options=options, clock=clock)
        if not passes:
            raise InputError("graph_cut found no photo-consistent surface: no voxel's colours agree below "
                             f"consistency_threshold={options.consistency_threshold} in {options.min_views}+ views")
        occupancy = occupancy_behind(grid, layout, passes, device=dev)
        field = np.where(occupancy, np.float32(-0.5), np.float32(0.5))
        vertices, faces, base = [], [], 0
        for p in passes:
            vertices.append(p.vertices)
            faces.append(p.faces + base)
            base += len(p.vertices)
        report = {"formulation": "height_field", "reference_cameras": list(layout.reference_cameras),
                  "layout": list(layout.shape), "smoothing": options.smoothing, "passes": [p.report for p in passes]}
        surface = (np.concatenate(vertices).astype(np.float32), np.concatenate(faces).astype(np.int32))

        def against_truth(vertices, faces, depths):
            return reference_depth_error(views, layout.reference_cameras[0], vertices, faces, dev)

        return MethodResult(field=field, occupancy=occupancy, report={"flow": report}, surface=surface,
                            against_truth=against_truth)
