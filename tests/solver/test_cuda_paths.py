"""The GPU-only branches of every method's whole run, taken on the CPU.

CI has no GPU, and a run on CUDA goes through code no CPU run reaches: marching cubes through the
band's kernels, the silhouette IoU counted where the depth was drawn, the push-relabel cut with
capacities quantised on the device, the carving sweeps replayed as captured launches. Here the
CPU device says it is CUDA, so those branches run (their kernels on the CPU) and must give the
CPU run's answer. Kernels are compared with their references on real GPUs in the other tests.
"""

import dataclasses
import sys

import pytest

import volrecon as vr
from volrecon import device as devices
from volrecon.device import Device, resolve_device
from volrecon.grid import available_host_memory
from volrecon.synthetic import make_scene

from ..conftest import HOST


class _CpuSayingCuda(Device):
    @property
    def is_cuda(self) -> bool:
        return True


@pytest.fixture
def cuda_branches_on_the_cpu(monkeypatch):
    run = sys.modules["volrecon.reconstruct"]
    cpu = resolve_device("cpu")
    monkeypatch.setattr(run, "resolve_device", lambda spec="auto": _CpuSayingCuda(cpu.name, "cpu taking the CUDA branches"))
    # The run may plan on the host's memory (a GPU memory cap another test set must not apply).
    def host_memory(device):
        return available_host_memory()

    monkeypatch.setattr(run, "free_memory", host_memory)
    monkeypatch.setattr(devices, "free_memory", host_memory)  # the convex solver asks it by module
    monkeypatch.setattr(run, "device_peak_bytes", lambda device: 0)


def _engines(result) -> tuple:
    """The max-flow engines a graph-cut run used (the height field cuts once per pass)."""
    flow = result.report["flow"]
    return tuple(sorted({p["engine"] for p in flow["passes"]} if "passes" in flow else {flow["engine"]}))


# The GPU machine's staged Warp has no CPU compiler, and runs these branches on its GPU anyway.
@pytest.mark.skipif(HOST != "cpu", reason="the host device is a GPU here: the CUDA branches run for real")
@pytest.mark.parametrize("method,scene", [("visual_hull", "cup"), ("graph_cut", "relief"), ("graph_cut", "cup"),
                                          ("space_carving", "cup"), ("convex", "cup")])
def test_cuda_branches_give_the_cpu_answer(request, method, scene):
    views = make_scene(scene, views=12, size=(160, 120), device=HOST)  # 30 degrees apart: each has stereo neighbours
    on_cpu = vr.reconstruct(views, method, resolution=32, device="cpu")
    request.getfixturevalue("cuda_branches_on_the_cpu")
    views = dataclasses.replace(views, _cache={})
    branched = vr.reconstruct(views, method, resolution=32, device="cpu")
    assert branched.report["device"] == "cpu taking the CUDA branches"
    assert len(branched.faces) > 0
    if method == "graph_cut":
        assert _engines(branched) == ("push_relabel",) and _engines(on_cpu) == ("bk",)
    if method != "visual_hull" and scene == "cup":
        assert branched.report["photo"]["rays_voted"] > 0
    assert branched.report["metrics"]["iou"] == pytest.approx(on_cpu.report["metrics"]["iou"], abs=0.02)
    assert branched.report["metrics"]["silhouette_iou_min"] == pytest.approx(
        on_cpu.report["metrics"]["silhouette_iou_min"], abs=0.02)
