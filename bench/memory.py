"""Measured peak memory of whole runs, per stage, against each method's estimate.

The peak is the process's resident set (VmHWM) above what it held when the run started, reset
at every stage (``/proc/self/clear_refs``), with glibc told to give large blocks back to the
system at once (MALLOC_MMAP_THRESHOLD_): otherwise freed arrays stay resident and the next
stage reuses them unseen. Each case runs in a fresh process after a small warm-up run, so kernel
compilation is not counted. Linux only.

    python3.11 dev.py bench --method memory --device cpu --json out.json
"""

from __future__ import annotations

import ctypes
import dataclasses
import gc
import json
import os
import subprocess
import sys

ENV = {"MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_TRIM_THRESHOLD_": "65536", "MALLOC_TOP_PAD_": "0"}
# Two resolutions per method, on scenes like a user's (cameras all around for the closed
# methods, on one side for the height field).
CASES = [
    ("sphere", {"views": 24, "size": [320, 240]}, "visual_hull", (96, 160), {}),
    ("cup", {"views": 16, "size": [240, 180]}, "convex", (48, 72), {"max_iterations": 20}),
    ("cup", {"views": 12, "size": [160, 120]}, "space_carving", (48, 64), {"max_rounds": 3}),
    ("relief", {"views": 10, "size": [240, 180]}, "graph_cut", (64, 96), {}),
    ("cup", {"views": 16, "size": [240, 180]}, "graph_cut", (48, 72), {"formulation": "volumetric"}),
]


def _status(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"{key} not in /proc/self/status")


def _reset_peak() -> None:
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def measure_here(scene: str, scene_kw: dict, method: str, resolution: int, options: dict, device: str = "cpu") -> dict:
    """One run's peak per stage above the resident set at its start (call in a fresh process
    started with :data:`ENV`)."""
    import numpy as np

    import volrecon as vr
    from volrecon.synthetic import make_scene

    views = dataclasses.replace(make_scene(scene, device=device, **scene_kw), ground_truth=None, _cache={})
    warm = 24 if scene.startswith("relief") else 16
    vr.reconstruct(views, method=method, resolution=warm, device=device, **options)
    views = dataclasses.replace(views, _cache={})
    libc = ctypes.CDLL("libc.so.6")
    stages: dict[str, int] = {}
    current = ["start"]

    def progress(fraction, stage):
        if stage != current[0]:
            stages[current[0]] = max(stages.get(current[0], 0), _status("VmHWM") - start)
            current[0] = stage
            _reset_peak()

    gc.collect()
    libc.malloc_trim(0)
    start = _status("VmRSS")
    _reset_peak()
    res = vr.reconstruct(views, method=method, resolution=resolution, device=device, progress=progress, **options)
    stages[current[0]] = max(stages.get(current[0], 0), _status("VmHWM") - start)
    from volrecon.device import resolve_device

    dev = resolve_device(device)
    hull_fill = float(vr.reconstruct(views, method="visual_hull", resolution=resolution, device=device,
                                     colors=False).occupancy.mean())
    estimate = vr.memory_estimate(method, views.cameras, resolution, vr.method_options(method, **options),
                                  device_is_cuda=dev.is_cuda, fill=hull_fill)
    bound = vr.memory_estimate(method, views.cameras, resolution, vr.method_options(method, **options),
                               device_is_cuda=dev.is_cuda, fill=1.0)
    return {"method": method, "scene": scene, "scene_options": scene_kw, "options": options, "device": dev.description,
            "resolution": resolution, "grid": res.report["grid"], "views": len(views),
            "pixels": int(sum(w * h for w, h in views.image_sizes)), "hull_fill": hull_fill,
            "faces": res.report["mesh"]["faces"], "layout": res.report.get("flow", {}).get("layout"),
            "peak_bytes": {"host": int(max(stages.values())), "device": res.report["peak_memory_bytes"]["device"]},
            "stage_peak_bytes": {k: int(v) for k, v in stages.items()},
            "estimate_bytes": {"host": estimate.host, "device": estimate.device},
            "bound_bytes": {"host": bound.host, "device": bound.device},
            "host_ratio": estimate.host / max(int(max(stages.values())), 1), "seconds": res.report["seconds"]}


def measure(case: tuple, resolution: int, device: str = "cpu") -> dict:
    """:func:`measure_here` in a fresh process with glibc's large blocks returned on free."""
    scene, scene_kw, method, _, options = case
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, **ENV,
           "PYTHONPATH": os.pathsep.join([root, os.path.join(root, "native"), os.environ.get("PYTHONPATH", "")])}
    code = ("import json, sys; from bench.memory import measure_here; "
            f"print('RECORD' + json.dumps(measure_here(*json.loads(sys.argv[1]))))")
    arg = json.dumps([scene, scene_kw, method, resolution, options, device])
    r = subprocess.run([sys.executable, "-c", code, arg], capture_output=True, text=True, env=env, timeout=1800)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RECORD")]
    if r.returncode != 0 or not lines:
        raise RuntimeError(f"memory probe failed ({r.returncode}): {r.stderr[-2000:]}")
    return json.loads(lines[-1][len("RECORD"):])


def run_memory(devices=("cpu",), methods=None) -> list[dict]:
    records = []
    for device in devices:
        for case in CASES:
            if methods and case[2] not in methods:
                continue
            for resolution in case[3]:
                rec = measure(case, resolution, device)
                records.append(rec)
                print(f"{rec['device']:<24} {rec['method']:<14} {rec['scene']:<7} {rec['resolution']:>4}  "
                      f"peak {rec['peak_bytes']['host'] / 1e6:8.1f} MB  estimate {rec['estimate_bytes']['host'] / 1e6:8.1f} MB"
                      f"  ({rec['host_ratio']:.2f})  bound {rec['bound_bytes']['host'] / 1e6:8.1f} MB", flush=True)
    return records
