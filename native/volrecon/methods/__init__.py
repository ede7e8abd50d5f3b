"""The reconstruction methods, one module or folder each, above the shared core (views, grid,
device, visual hull, photo-consistency, mesh, metrics). :func:`methods` is the registry."""

from __future__ import annotations

from ..errors import InputError
from .base import MemoryEstimate, Method, MethodOptions, MethodResult, RunContext, RunPlan, SurfaceVoxels
from .convex import ConvexFusion
from .graph_cut import GraphCut
from .space_carving import SpaceCarving
from .visual_hull import VisualHull

_REGISTRY = {m.name: m for m in (VisualHull(), ConvexFusion(), SpaceCarving(), GraphCut())}


def methods() -> dict[str, Method]:
    """Every method by name, in the order a menu lists them; each has ``.Options``."""
    return dict(_REGISTRY)


def get_method(name) -> Method:
    """The method called ``name``, or InputError listing the ones there are."""
    if isinstance(name, Method):
        return name
    if name not in _REGISTRY:
        raise InputError(f"unknown method {name!r}; choose one of {', '.join(_REGISTRY)}")
    return _REGISTRY[name]


__all__ = ["MemoryEstimate", "Method", "MethodOptions", "MethodResult", "RunContext", "RunPlan", "SurfaceVoxels",
           "get_method", "methods"]
