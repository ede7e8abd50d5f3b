"""Each method's memory estimate against the measured peak of whole runs, and the refusal of a
grid too large for the method, naming the method's own largest resolution."""

import re
import sys

import pytest

import volrecon as vr
from volrecon.synthetic import make_scene

from ..conftest import HOST, ROOT

sys.path.insert(0, str(ROOT))
from bench.memory import CASES, measure  # noqa: E402


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="peak memory is read from /proc (Linux)")
@pytest.mark.parametrize("case", CASES, ids=[f"{c[2]}-{c[0]}" for c in CASES])
def test_estimate_within_a_quarter_of_the_measured_peak(case):
    for resolution in case[3]:
        rec = measure(case, resolution, HOST)
        peak, estimate = rec["peak_bytes"]["host"], rec["estimate_bytes"]["host"]
        print(f"{case[2]} {case[0]} {resolution}: peak {peak / 1e6:.1f} MB, estimate {estimate / 1e6:.1f} MB")
        assert 0.75 <= estimate / peak <= 1.25, rec
        assert rec["bound_bytes"]["host"] >= estimate  # the pixel-free check uses the bound
        if rec["device_ratio"] is not None:  # a GPU run: its device side too
            print(f"    GPU: peak {rec['peak_bytes']['device'] / 1e6:.1f} MB, "
                  f"estimate {rec['estimate_bytes']['device'] / 1e6:.1f} MB")
            assert 0.75 <= rec["device_ratio"] <= 1.25, rec


def test_refusal_names_the_methods_own_largest_resolution():
    views = make_scene("cup", views=8, size=(80, 60), device=HOST)
    limit = 60_000_000
    largest = {}
    for method in vr.methods():
        with pytest.raises(vr.InputError, match=rf"the largest resolution that fits {method} is (\d+)") as info:
            vr.plan_run(views.cameras, method, 2000, memory_limit=limit)
        r = int(re.search(rf"the largest resolution that fits {method} is (\d+)", str(info.value)).group(1))
        assert vr.memory_estimate(method, views.cameras, r).host <= limit < \
            vr.memory_estimate(method, views.cameras, r + 1).host
        vr.plan_run(views.cameras, method, r, memory_limit=limit)  # the offer is taken
        largest[method] = r
    assert largest["graph_cut"] < largest["visual_hull"]  # a method's own cost, not the hull's


def test_options_are_checked_on_construction_and_before_any_work():
    Options = vr.methods()["space_carving"].Options
    with pytest.raises(vr.InputError, match=r"space_carving option threshold must be a number > 0, got -0.1"):
        Options(threshold=-0.1)
    with pytest.raises(vr.InputError, match=r"start must be one of 'hull', 'box'"):
        Options(start="sphere")
    with pytest.raises(vr.InputError, match=r"unknown option\(s\) for convex: colour"):
        vr.method_options("convex", colour=1)
    with pytest.raises(vr.InputError, match=r"convex option epsilon_start \(1e-05\) must not be below epsilon"):
        vr.methods()["convex"].Options(epsilon_start=1e-5)
    opts = vr.methods()["graph_cut"].Options(reference_cameras=[0, 3])
    assert opts.reference_cameras == (0, 3)
    with pytest.raises(dataclasses_frozen()):
        opts.formulation = "volumetric"
    views = make_scene("sphere", views=6, size=(64, 48), device=HOST)
    with pytest.raises(vr.InputError, match="names a view past the last of the 6 views"):
        vr.reconstruct(views, method="graph_cut", resolution=16, device=HOST,
                       options=vr.methods()["graph_cut"].Options(reference_cameras=(0, 9)))
    same = vr.reconstruct(views, method="convex", resolution=16, device=HOST, max_iterations=5)
    typed = vr.reconstruct(views, method="convex", resolution=16, device=HOST,
                           options=vr.methods()["convex"].Options(max_iterations=5))
    assert (same.vertices == typed.vertices).all()


def dataclasses_frozen():
    import dataclasses

    return dataclasses.FrozenInstanceError
