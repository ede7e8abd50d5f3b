"""What users feed the solver by mistake, and machines that lack a GPU or run out of its memory:
each a clear message naming the view or value, or a run that falls back to the CPU and says so."""

import dataclasses
import importlib

import numpy as np
import pytest

import volrecon as vr
import volrecon.device
from volrecon.synthetic import make_scene

from ..conftest import HOST

reconstruct_module = importlib.import_module("volrecon.reconstruct")  # the package exports the function by this name


@pytest.fixture(scope="module")
def views():
    return make_scene("sphere", views=8, size=(96, 72), device=HOST)


def test_camera_inside_the_box(views):
    centre = -views.world_to_cam[2][:3, :3].T @ views.world_to_cam[2][:3, 3]
    box = (-np.abs(centre) - 0.5, np.abs(centre) + 0.5)
    with pytest.raises(vr.InputError, match="camera 'sphere_002' is inside the reconstruction box"):
        vr.reconstruct(views.with_box(box), resolution=24, device=HOST)


def test_every_mask_full(views):
    full = dataclasses.replace(views, masks=[np.full_like(m, 255) for m in views.masks])
    with pytest.raises(vr.InputError, match="every mask is full"):
        vr.reconstruct(full, resolution=24, device=HOST)
    # A method that needs silhouettes says which ones do not.
    with pytest.raises(vr.InputError, match="leaves convex only the box.*graph_cut.*space_carving with start='box'"):
        vr.reconstruct(full, method="convex", resolution=24, device=HOST)


def test_methods_without_silhouettes_run_on_full_masks(views):
    """The height-field graph cut and Space Carving from the box read the colours alone: masks
    that are object everywhere (or none at all) change nothing for them."""
    relief = make_scene("relief", views=8, size=(160, 120), device=HOST)
    full = dataclasses.replace(relief, masks=[np.full_like(m, 255) for m in relief.masks])
    with_masks = vr.reconstruct(relief, method="graph_cut", resolution=32, device=HOST, colors=False)
    without = vr.reconstruct(full, method="graph_cut", resolution=32, device=HOST, colors=False)
    assert without.report["flow"]["formulation"] == "height_field"
    assert without.report["metrics"]["depth_median_pixels"] < 1.5
    assert without.report["metrics"]["depth_coverage"] > 0.5 * with_masks.report["metrics"]["depth_coverage"]
    sphere_full = dataclasses.replace(views, masks=[np.full_like(m, 255) for m in views.masks])
    carved = vr.reconstruct(sphere_full, method="space_carving", resolution=16, device=HOST, colors=False,
                            start="box", threshold=0.1)
    assert 0 < carved.report["carved"]["kept_voxels"] < carved.report["carved"]["start_voxels"]


def test_views_that_disagree_name_the_odd_one(views):
    masks = [m.copy() for m in views.masks]
    masks[5][:] = 0
    masks[5][:4, :4] = 255  # a corner no other view's silhouette reaches
    with pytest.raises(vr.EmptyResult, match=r"hull is empty.*view 'sphere_005' disagrees with the others"):
        vr.reconstruct(dataclasses.replace(views, masks=masks), resolution=32, device=HOST)


def test_an_empty_hull_from_a_box_off_the_object_says_so(views):
    lo, hi = views.box_corners().min(0), views.box_corners().max(0)
    above = (lo + hi) / 2 + [0, 0, 0.7 * (hi - lo)[2]]  # over the sphere, where every mask is background
    small = views.with_box((above - 0.1 * (hi - lo), above + 0.1 * (hi - lo)))
    with pytest.raises(vr.EmptyResult, match=r"hull is empty.*the box cuts the object off.*Auto Box"):
        vr.reconstruct(small, resolution=24, device=HOST)


def test_missing_gpu_falls_back_to_the_cpu_with_a_warning(views, monkeypatch):
    monkeypatch.setattr(reconstruct_module, "cuda_devices", lambda: [])
    result = vr.reconstruct(views, resolution=24, device="cuda")
    assert result.report["device"] == "cpu"
    assert result.report["warnings"] == ["device 'cuda' was asked for, but Warp finds no CUDA GPU here; ran on the CPU"]


def test_out_of_memory_mid_run_runs_again_on_the_cpu(views, monkeypatch):
    """The first attempt fails the way Warp fails to allocate on a GPU; the run goes on on the CPU."""
    real = reconstruct_module._reconstruct_on
    attempts = []

    def gpu_then_cpu(dev, **run):
        attempts.append(dev.name)
        if len(attempts) == 1:
            raise RuntimeError("Failed to allocate 81604378624 bytes on device 'cuda:0'")
        return real(dev, **run)

    monkeypatch.setattr(reconstruct_module, "_reconstruct_on", gpu_then_cpu)
    monkeypatch.setattr(reconstruct_module, "_device_for_run",
                        lambda requested, method, plan: (volrecon.device.Device("cuda:0", "cuda:0 (pretend)"), []))
    result = vr.reconstruct(views, resolution=24, device="cuda")
    assert attempts == ["cuda:0", "cpu"] and result.report["device"] == "cpu"
    assert "ran out of memory mid-run" in result.report["warnings"][0]
    assert result.report["metrics"]["silhouette_iou_min"] > 0.9


def test_other_gpu_errors_are_not_hidden(views, monkeypatch):
    def broken(dev, **run):
        raise RuntimeError("an unrelated bug")

    monkeypatch.setattr(reconstruct_module, "_reconstruct_on", broken)
    monkeypatch.setattr(reconstruct_module, "_device_for_run",
                        lambda requested, method, plan: (volrecon.device.Device("cuda:0", "cuda:0 (pretend)"), []))
    with pytest.raises(RuntimeError, match="unrelated bug"):
        vr.reconstruct(views, resolution=24, device="cuda")


def test_a_grid_over_the_gpu_memory_cap_runs_on_the_cpu(views, monkeypatch):
    plan = vr.plan_run(views.cameras, "visual_hull", 64)
    need = vr.memory_estimate("visual_hull", views.cameras, 64, device_is_cuda=True).device
    monkeypatch.setattr(reconstruct_module, "resolve_device",
                        lambda requested: volrecon.device.Device("cuda:0", "cuda:0 (pretend)") if requested != "cpu"
                        else volrecon.device.Device("cpu", "cpu"))
    monkeypatch.setattr(reconstruct_module, "cuda_devices", lambda: ["cuda:0"])
    monkeypatch.setattr(reconstruct_module, "free_memory", lambda dev: need - 1)
    dev, warnings = reconstruct_module._device_for_run("cuda", plan.method, plan)
    assert dev.name == "cpu" and "of cuda:0 (pretend) may be used; ran on the CPU" in warnings[0]
    monkeypatch.setattr(reconstruct_module, "free_memory", lambda dev: need + 1)
    assert reconstruct_module._device_for_run("cuda", plan.method, plan) == \
        (volrecon.device.Device("cuda:0", "cuda:0 (pretend)"), [])


def test_gpu_memory_cap_setting():
    with pytest.raises(vr.InputError, match="positive number of bytes"):
        volrecon.device.configure(gpu_memory_cap=0)
    volrecon.device.configure(gpu_memory_cap=123)
    try:
        assert volrecon.device.free_memory(volrecon.device.Device("cpu", "cpu")) > 123  # the cap is for GPUs
    finally:
        volrecon.device.configure(gpu_memory_cap=None)
