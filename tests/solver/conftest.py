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
