"""Measured peak memory of whole runs, per stage, against each method's estimate.

The host's peak is the process's resident set (VmHWM) above what it held when the run started,
reset at every stage (``/proc/self/clear_refs``), with glibc told to give large blocks back to
the system at once (MALLOC_MMAP_THRESHOLD_): otherwise freed arrays stay resident and the next
stage reuses them unseen. Where clear_refs is refused (gVisor), a thread samples VmRSS every
millisecond instead. The GPU's peak is its memory pool's high-water mark above the pool's use at
the run's start, reset at every stage (cuMemPoolSetAttribute). Each case runs in a fresh process
after a small warm-up run, so kernel compilation is not counted. Linux only.

    python3.11 dev.py bench --method memory --device cpu --json out.json      # estimate vs peak
    python3.11 dev.py bench --method memory --device cpu --fit                # the model's coefficients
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


# The runs the coefficients of volrecon/methods/memory_model.py are fitted on: other scenes, view
# counts, image sizes and resolutions than CASES.
FIT_CASES = [
    ("sphere", {"views": 12, "size": [200, 150]}, "visual_hull", (64, 128, 192), {}),
    ("sphere", {"views": 32, "size": [400, 300]}, "visual_hull", (64, 128), {}),
    ("torus", {"views": 20, "size": [320, 240]}, "visual_hull", (96,), {}),
    ("cup", {"views": 12, "size": [160, 120]}, "convex", (40, 64), {"max_iterations": 10}),
    ("cup", {"views": 24, "size": [320, 240]}, "convex", (40, 72), {"max_iterations": 10}),
    ("sphere", {"views": 16, "size": [200, 150]}, "convex", (56,), {"max_iterations": 10}),
    ("cup", {"views": 12, "size": [160, 120]}, "space_carving", (40, 64), {"max_rounds": 2}),
    ("cup", {"views": 20, "size": [240, 180]}, "space_carving", (48,), {"max_rounds": 2}),
    ("relief", {"views": 10, "size": [160, 120]}, "graph_cut", (48, 80, 112), {}),
    ("relief", {"views": 16, "size": [320, 240]}, "graph_cut", (64,), {}),
    ("cup", {"views": 12, "size": [160, 120]}, "graph_cut", (40, 64, 80), {"formulation": "volumetric"}),
    ("sphere", {"views": 20, "size": [240, 180]}, "graph_cut", (56,), {"formulation": "volumetric"}),
]
# The README's table: each method at 256^3 and 512^3 on the views the whole-run benches use
# (all 256^3 runs first, so that a time limit leaves the smaller size measured for every method).
_CUP_VIEWS = {"views": 36, "size": [1024, 768]}
_RELIEF_VIEWS = {"views": 12, "size": [640, 480]}
SIZE_CASES = [(scene, kw, method, (n,), {})
              for n in (256, 512)
              for scene, kw, method in (("cup", _CUP_VIEWS, "visual_hull"), ("relief", _RELIEF_VIEWS, "graph_cut"),
                                        ("cup", _CUP_VIEWS, "space_carving"), ("cup", _CUP_VIEWS, "convex"))]
# Per model of memory_model.py: the terms each stage is fitted with.
FIT_TERMS = {
    "pipeline": ("N", "P", "F", "MB"),
    "convex": ("N", "D", "VD", "P", "F", "MB"),
    "space_carving": ("N", "P", "F", "MB"),
    "graph_cut_volumetric": ("N", "D", "P", "MB"),
    "graph_cut_height_field": ("L", "P", "MB"),
}
PIPELINE_STAGES = ("carve", "mesh", "colors", "metrics")
TRUTH_STAGE = "ground_truth"  # as volrecon.reconstruct names it


def model_of(rec: dict) -> str:
    if rec["method"] == "graph_cut":
        return "graph_cut_height_field" if rec["layout"] else "graph_cut_volumetric"
    return rec["method"]


def fit(records: list[dict], side: str) -> dict:
    """Coefficients per model and stage, by non-negative least squares on the relative error of
    each stage's peak; ``side`` "host" or "device". The visual hull's runs give the pipeline's."""
    import numpy as np
    from scipy.optimize import nnls

    key = "stage_peak_bytes" if side == "host" else "stage_peak_device_bytes"
    out: dict = {}
    for model, names in FIT_TERMS.items():
        source = "visual_hull" if model == "pipeline" else model
        recs = [r for r in records if model_of(r) == source]
        stages = sorted({s for r in recs for s in r[key]} - {"start", "done", "upload", "prepare", "download",
                                                             TRUTH_STAGE})
        if model != "pipeline":  # a method's own stages, and the pipeline's where it holds more than the hull
            stages = [s for s in stages if s not in PIPELINE_STAGES or model in ("space_carving", "convex")]
        for stage in stages:
            rows = [r for r in recs if r[key].get(stage, 0) > 0]
            if not rows:
                continue
            A = np.array([[r["terms"][n] for n in names] for r in rows], float)
            y = np.array([r[key][stage] for r in rows], float)
            c, _ = nnls(A / y[:, None], np.ones(len(y)))
            out.setdefault(model, {})[stage] = {n: round(float(v), 3) for n, v in zip(names, c) if v > 0}
            ratios = (A @ c) / y
            print(f"{side:<6} {model:<24} {stage:<12} {out[model][stage]}  fit/measured "
                  f"{ratios.min():.2f}-{ratios.max():.2f}", flush=True)
    return out


def estimate_of(rec: dict, device_is_cuda: bool):
    """The model's estimate for a measured record, from the terms it recorded (so a record taken
    before the model's coefficients changed can be checked against the new ones)."""
    from volrecon.methods import memory_model

    model = model_of(rec)
    stages = memory_model.stages_of_terms("pipeline", rec["terms"])
    if model != "visual_hull":
        stages.merge(memory_model.stages_of_terms(model, rec["terms"]))
    return stages.estimate(device_is_cuda)


def _status(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"{key} not in /proc/self/status")


class _HostPeak:
    """The resident set's peak since the last reset: VmHWM after clear_refs, or sampled."""

    def __init__(self):
        import threading

        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            self.sampled = False
        except OSError:
            self.sampled = True
            self._max = _status("VmRSS")
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()

    def _sample(self):
        while not self._stop.wait(0.001):
            self._max = max(self._max, _status("VmRSS"))

    def reset(self) -> None:
        if self.sampled:
            self._max = _status("VmRSS")
        else:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")

    def peak(self) -> int:
        return max(self._max, _status("VmRSS")) if self.sampled else _status("VmHWM")

    def close(self) -> None:
        if self.sampled:
            self._stop.set()


class _DevicePeak:
    """The CUDA memory pool's used-memory high-water mark since the last reset (where the driver
    refuses the reset, since the run's start: then every stage reads the run's peak so far)."""

    USED_MEM_CURRENT, USED_MEM_HIGH = 7, 8  # CUmemPool_attribute

    def __init__(self, ordinal: int):
        self.cuda = ctypes.CDLL("libcuda.so.1")
        self.pool = ctypes.c_void_p()
        device = ctypes.c_int()
        if self.cuda.cuDeviceGet(ctypes.byref(device), ordinal) != 0 or \
                self.cuda.cuDeviceGetMemPool(ctypes.byref(self.pool), device) != 0:
            raise RuntimeError("cannot reach the CUDA device's memory pool")
        self.resettable = True

    def _get(self, attribute: int) -> int:
        value = ctypes.c_uint64()
        if self.cuda.cuMemPoolGetAttribute(self.pool, attribute, ctypes.byref(value)) != 0:
            raise RuntimeError("cuMemPoolGetAttribute failed")
        return int(value.value)

    def current(self) -> int:
        return self._get(self.USED_MEM_CURRENT)

    def reset(self) -> None:
        zero = ctypes.c_uint64(0)  # sets the mark to the current use
        if self.resettable and self.cuda.cuMemPoolSetAttribute(self.pool, self.USED_MEM_HIGH, ctypes.byref(zero)) != 0:
            self.resettable = False

    def peak(self) -> int:
        return self._get(self.USED_MEM_HIGH)


def measure_here(scene: str, scene_kw: dict, method: str, resolution: int, options: dict, device: str = "cpu") -> dict:
    """One run's peak per stage above the use at its start, on the host and on a GPU (call in a
    fresh process started with :data:`ENV`)."""
    import volrecon as vr
    from volrecon.device import resolve_device, warp
    from volrecon.methods import memory_model
    from volrecon.methods.base import RunPlan
    from volrecon.synthetic import make_scene

    dev = resolve_device(device)
    views = dataclasses.replace(make_scene(scene, device=device, **scene_kw), ground_truth=None, _cache={})
    warm = 24 if scene.startswith("relief") else 16
    vr.reconstruct(views, method=method, resolution=warm, device=device, **options)
    views = dataclasses.replace(views, _cache={})
    libc = ctypes.CDLL("libc.so.6")
    gpu = _DevicePeak(int(dev.name.split(":")[1])) if dev.is_cuda else None
    host_stages: dict[str, int] = {}
    device_stages: dict[str, int] = {}
    current = ["start"]

    def close_stage():
        name = current[0]
        host_stages[name] = max(host_stages.get(name, 0), host.peak() - host_start)
        if gpu is not None:
            device_stages[name] = max(device_stages.get(name, 0), gpu.peak() - device_start)

    def progress(fraction, stage):
        if stage != current[0]:
            close_stage()
            current[0] = stage
            host.reset()
            if gpu is not None:
                gpu.reset()

    gc.collect()
    libc.malloc_trim(0)
    if gpu is not None:
        warp().synchronize_device(dev.name)
        device_start = gpu.current()
        gpu.reset()
    host_start = _status("VmRSS")
    host = _HostPeak()
    try:
        res = vr.reconstruct(views, method=method, resolution=resolution, device=device, progress=progress,
                             **options)
        if gpu is not None:
            warp().synchronize_device(dev.name)
        close_stage()
    finally:
        host.close()
    hull_fill = float(vr.reconstruct(views, method="visual_hull", resolution=resolution, device=device,
                                     colors=False).occupancy.mean())
    opts = vr.method_options(method, **options)
    estimate = vr.memory_estimate(method, views.cameras, resolution, opts, device_is_cuda=dev.is_cuda, fill=hull_fill)
    bound = vr.memory_estimate(method, views.cameras, resolution, opts, device_is_cuda=dev.is_cuda, fill=1.0)
    m = vr.get_method(method)
    plan = RunPlan(cameras=views.cameras, grid=vr.grid.make_grid(views.box_to_world, resolution, check_memory=False))
    layout = m.layout_shape(plan, opts) if hasattr(m, "layout_shape") else None
    # The comparison with a scene's known shape is bench-only, as it is outside the run's total.
    counted = [s for s in host_stages if s != TRUTH_STAGE]
    peak = {"host": int(max(host_stages[s] for s in counted)),
            "device": int(max((device_stages[s] for s in device_stages if s != TRUTH_STAGE), default=0))}
    return {"method": method, "scene": scene, "scene_options": scene_kw, "options": options, "device": dev.description,
            "resolution": resolution, "grid": res.report["grid"], "views": len(views),
            "pixels": int(sum(w * h for w, h in views.image_sizes)), "hull_fill": hull_fill,
            "faces": res.report["mesh"]["faces"], "layout": res.report.get("flow", {}).get("layout"),
            "terms": memory_model.terms(plan, hull_fill, layout), "host_sampled": host.sampled,
            "device_stages_reset": gpu.resettable if gpu is not None else None,
            "peak_bytes": peak, "stage_peak_bytes": {k: int(v) for k, v in host_stages.items()},
            "stage_peak_device_bytes": {k: int(v) for k, v in device_stages.items()},
            "estimate_bytes": {"host": estimate.host, "device": estimate.device},
            "bound_bytes": {"host": bound.host, "device": bound.device},
            "host_ratio": estimate.host / max(peak["host"], 1),
            "device_ratio": estimate.device / peak["device"] if peak["device"] else None,
            "seconds": res.report["seconds"]}


def measure(case: tuple, resolution: int, device: str = "cpu") -> dict:
    """:func:`measure_here` in a fresh process with glibc's large blocks returned on free."""
    scene, scene_kw, method, _, options = case
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, **ENV,
           "PYTHONPATH": os.pathsep.join([root, os.path.join(root, "native"), os.environ.get("PYTHONPATH", "")])}
    code = ("import json, sys; from bench.memory import measure_here; "
            f"print('RECORD' + json.dumps(measure_here(*json.loads(sys.argv[1]))))")
    arg = json.dumps([scene, scene_kw, method, resolution, options, device])
    r = subprocess.run([sys.executable, "-c", code, arg], capture_output=True, text=True, env=env,
                       timeout=float(os.environ.get("MEMORY_CASE_SECONDS", 1800)))
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RECORD")]
    if r.returncode != 0 or not lines:
        raise RuntimeError(f"memory probe failed ({r.returncode}): {r.stderr[-2000:]}")
    return json.loads(lines[-1][len("RECORD"):])


def run_memory(devices=("cpu",), methods=None, cases=None) -> list[dict]:
    """Each case at each of its resolutions on each device: the measured peak beside the estimate."""
    records = []
    for device in devices:
        for case in cases or CASES:
            if methods and case[2] not in methods:
                continue
            for resolution in case[3]:
                try:
                    rec = measure(case, resolution, device)
                except (RuntimeError, subprocess.TimeoutExpired) as exc:
                    # One case that fails or runs out of time is a result; the others still run.
                    print(f"{device:<24} {case[2]:<14} {case[0]:<7} {resolution:>4}  failed: {str(exc)[-400:]}", flush=True)
                    records.append({"method": case[2], "scene": case[0], "resolution": resolution, "device": device,
                                    "error": str(exc)[-2000:]})
                    continue
                records.append(rec)
                line = (f"{rec['device']:<24} {rec['method']:<14} {rec['scene']:<7} {rec['resolution']:>4}  host: peak "
                        f"{rec['peak_bytes']['host'] / 1e6:8.1f} MB estimate {rec['estimate_bytes']['host'] / 1e6:8.1f} MB "
                        f"({rec['host_ratio']:.2f})")
                if rec["device_ratio"] is not None:
                    line += (f"  GPU: peak {rec['peak_bytes']['device'] / 1e6:8.1f} MB estimate "
                             f"{rec['estimate_bytes']['device'] / 1e6:8.1f} MB ({rec['device_ratio']:.2f})")
                print(line, flush=True)
    return records
