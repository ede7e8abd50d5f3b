import os

import pytest

from volrecon.device import available_devices

from ..conftest import HOST


def test_devices():
    """cpu and every CUDA device Warp sees (or VOLRECON_TEST_DEVICES): the same test body runs on each."""
    if os.environ.get("VOLRECON_TEST_DEVICES"):
        return os.environ["VOLRECON_TEST_DEVICES"].split(",")
    return [d for d in available_devices() if d == "cpu" or d.startswith("cuda")]


@pytest.fixture(params=test_devices())
def device(request):
    return request.param


@pytest.fixture(scope="session")
def sphere_views():
    from volrecon.synthetic import make_scene

    return make_scene("sphere", views=24, size=(320, 240), device=HOST)


def scene_with_hull(name: str, *, views: int, size: tuple[int, int], resolution: int):
    """A small synthetic scene on the host with its grid, visual hull and nearest depths."""
    from volrecon import hull
    from volrecon.device import resolve_device
    from volrecon.grid import make_grid
    from volrecon.synthetic import make_scene
    from volrecon.timing import StageClock

    view_set = make_scene(name, views=views, size=size, device=HOST)
    grid = make_grid(view_set.box_to_world, resolution)
    dev = resolve_device(HOST)
    occupancy = hull.visual_hull(view_set, grid, dev, StageClock(dev)).occupancy
    return view_set, grid, occupancy, hull.check_box_in_view(view_set, grid)
