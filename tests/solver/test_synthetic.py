"""The analytic scenes: the Warp distance against its numpy twin, and the renders against the truth."""

import numpy as np
import pytest

import volrecon as vr
from volrecon import synthetic
from volrecon.device import resolve_device, warp
from volrecon.grid import make_grid

from ..conftest import HOST

wp = warp()


@wp.kernel
def _distances(kind: int, points: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.float32)):
    t = wp.tid()
    out[t] = synthetic.scene_sdf(kind, points[t])


@pytest.mark.parametrize("name", synthetic.SCENES)
def test_warp_distance_matches_numpy(device, name):
    dev = resolve_device(device)
    lo, hi = (np.array(b) for b in synthetic._BOXES[name])
    points = np.random.default_rng(0).uniform(lo - 0.1, hi + 0.1, (4000, 3)).astype(np.float32)
    out = wp.empty(len(points), dtype=wp.float32, device=dev.name)
    wp.launch(_distances, dim=len(points), device=dev.name,
              inputs=[synthetic._KIND[name], wp.array(points, dtype=wp.vec3, device=dev.name), out])
    want = synthetic.scene_sdf_np(name, points)
    assert np.count_nonzero(want < 0) > 100  # the points reach inside the shape
    np.testing.assert_allclose(out.numpy(), want, atol=2e-5)


@pytest.mark.parametrize("name, hull_iou_below", [("bowl", 0.5), ("vase", 0.5), ("carved_box", 0.9), ("eyes", 0.97)])
def test_concave_scenes_hide_a_concavity_from_every_silhouette(name, hull_iou_below):
    """The renders show the shape (the hull holds the truth), and the hull fills a concavity."""
    views = synthetic.make_scene(name, views=12, size=(160, 120), device=HOST)
    assert all(0.05 < np.mean(m > 0) < 0.6 for m in views.masks)
    run = vr.reconstruct(views, resolution=48, device=HOST, colors=False)
    truth = views.ground_truth.occupancy(make_grid(views.box_to_world, 48))
    assert (truth & run.occupancy).sum() > 0.98 * truth.sum()
    assert run.report["metrics"]["iou"] < hull_iou_below
    assert run.report["metrics"]["silhouette_iou_min"] > 0.95
