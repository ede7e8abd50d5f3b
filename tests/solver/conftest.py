import pytest

from volrecon.device import available_devices


def test_devices():
    """cpu always, every CUDA device Warp sees: the same test body runs on each."""
    return [d for d in available_devices() if d == "cpu" or d.startswith("cuda")]


@pytest.fixture(params=test_devices())
def device(request):
    return request.param


@pytest.fixture(scope="session")
def sphere_views():
    from volrecon.synthetic import make_scene

    return make_scene("sphere", views=24, size=(320, 240), device="cpu")
