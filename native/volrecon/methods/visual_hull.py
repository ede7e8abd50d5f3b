"""The visual hull as a method of its own: the intersection of the silhouette cones, smooth at
the silhouettes' edges. Every other method starts from it (the pipeline computes it)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from .base import Method, MethodOptions, MethodResult, RunContext, RunPlan, StageMemory


@dataclass(frozen=True)
class VisualHullOptions(MethodOptions):
    """The visual hull has no options of its own."""

    method_name: ClassVar[str] = "visual_hull"


class VisualHull(Method):
    name = "visual_hull"
    label = "Visual Hull"
    description = "Intersection of the silhouette cones"
    Options = VisualHullOptions
    needs_photos = False
    stages = ()

    def memory(self, plan: RunPlan, options, *, fill: float = 1.0) -> StageMemory:
        return StageMemory()

    def run(self, ctx: RunContext, options) -> MethodResult:
        return MethodResult(field=ctx.hull.field, occupancy=ctx.hull.occupancy, report={})
