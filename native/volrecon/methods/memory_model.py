"""What a run costs in memory, stage by stage (placeholder: calibrated below)."""

from __future__ import annotations

from .base import RunPlan, StageMemory


def pipeline_memory(plan: RunPlan, fill: float) -> StageMemory:
    return StageMemory()


def convex_memory(plan, options, fill):
    return StageMemory()


def space_carving_memory(plan, options, fill):
    return StageMemory()


def graph_cut_memory(plan, options, fill, layout_shape):
    return StageMemory()
