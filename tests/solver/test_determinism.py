"""The same input on the same device gives the same mesh, bit for bit, for every method."""

import numpy as np
import pytest

import volrecon as vr
from volrecon.synthetic import make_scene

from ..conftest import HOST


@pytest.fixture(scope="module")
def scenes():
    return {"cup": make_scene("cup", views=12, size=(96, 72), device=HOST),
            "relief": make_scene("relief", views=10, size=(160, 120), device=HOST)}


@pytest.mark.parametrize("method, scene, options", [
    ("visual_hull", "cup", {}),
    ("convex", "cup", {"max_iterations": 30}),
    ("space_carving", "cup", {}),
    ("graph_cut", "relief", {}),
    ("graph_cut", "cup", {}),
])
def test_same_input_same_mesh(device, scenes, method, scene, options):
    runs = [vr.reconstruct(scenes[scene], method=method, resolution=24, device=device, **options) for _ in range(2)]
    a, b = runs
    assert len(a.faces) > 0
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.occupancy, b.occupancy)
    if a.colors is not None:
        np.testing.assert_array_equal(a.colors, b.colors)


def test_nan_in_a_photo_names_the_view(scenes):
    v = scenes["cup"]
    images = [im.copy() for im in v.images]
    images[3][5, 7, 1] = np.nan
    images[3][6, 7, :] = np.inf
    with pytest.raises(vr.InputError, match=r"view 3 \(cup_003\): 2 pixel\(s\) of the image are NaN or infinite"):
        vr.ViewSet(K=v.K, world_to_cam=v.world_to_cam, masks=v.masks, images=images, bbox=v.box_to_world,
                   names=v.names)
