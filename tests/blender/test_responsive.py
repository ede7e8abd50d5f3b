"""The UI's side of a run: the job a timer polls (views on the main thread, the solve on a worker),
how long the main thread stalls, cancelling at every stage, undo, and the mask preview."""

import json
import threading
import time

import bpy
import numpy as np
import pytest

from addon import scene_io
from addon.job import CANCELLED, FINISHED, RUNNING, SolveJob
from addon.preferences import writable_folder
from sample_scenes import scenes

from .conftest import snapshot

TICK = 0.05  # seconds between timer events (the operator asks for 0.1)


def _photo_scene(tmp_path, *, cameras=12, size=(160, 120)):
    """A scene whose photos are in a folder, as a user's would be."""
    scene = scenes.build("sphere", cameras=cameras, size=size, samples=1)
    views = scene_io.gather_views(scene, scene_io.Options(box="Reconstruction Box"))
    from skimage import io

    for name, img, mask in zip(views.names, views.images, views.masks):
        io.imsave(tmp_path / f"{name}.png", (np.dstack([img, mask / 255.0]) * 255).astype(np.uint8),
                  check_contrast=False)
    return scene


class _WatchedJob(SolveJob):
    """A job that notes every stage the solver reports, and presses Esc when ``cancel_at`` begins,
    or ``cancel_after`` seconds into it."""

    def __init__(self, scene, options, cancel_at=None, cancel_after=0.0):
        super().__init__(scene, options)
        self.seen, self.cancel_at, self.cancel_after, self.cancelled_at = [], cancel_at, cancel_after, None
        self._timer = None

    def _progress(self, fraction, stage):
        super()._progress(fraction, stage)
        if not self.seen or self.seen[-1] != stage:
            self.seen.append(stage)
        if stage == self.cancel_at and self.cancelled_at is None and self._timer is None:
            if self.cancel_after > 0:
                self._timer = threading.Timer(self.cancel_after, self._press_esc)
                self._timer.start()
            else:
                self._press_esc()

    def _press_esc(self):
        self.cancelled_at = time.perf_counter()
        self.cancel()


def _drive(job):
    """Poll ``job`` as the operator's timer would. Returns the final state and the longest stall of
    the main thread per phase: the time a tick took beyond its sleep (the poll itself, plus any wait
    for the worker to let go of the interpreter)."""
    stalls = {"views": 0.0, "solve": 0.0, "landing": 0.0}
    state = RUNNING
    while state == RUNNING:
        t0 = time.perf_counter()
        time.sleep(TICK)
        phase = "views" if job.stage == "views" else "solve"
        state = job.poll()
        if state == FINISHED:
            phase = "landing"
        stalls[phase] = max(stalls[phase], time.perf_counter() - t0 - TICK)
    return state, stalls


def test_main_thread_stays_responsive_at_128(tmp_path, empty_scene):
    scene = _photo_scene(tmp_path)
    opts = scene_io.Options(source="FOLDER", folder=str(tmp_path), resolution=128, box="Reconstruction Box")
    t0 = time.perf_counter()
    state, stalls = _drive(SolveJob(scene, opts))
    total = time.perf_counter() - t0
    report = json.loads(scene.volrecon.result[scene_io.REPORT_KEY])
    print(f"visual hull 128^3, 12 photos 160x120, CPU: run {total:.1f} s; longest main-thread stall: "
          f"views {1000 * stalls['views']:.0f} ms, solve {1000 * stalls['solve']:.0f} ms, "
          f"landing the mesh {1000 * stalls['landing']:.0f} ms")
    assert state == FINISHED and report["grid"] == [128, 128, 128]
    # A regression check, not a speed target (measured: tens of ms): a solve that held the
    # interpreter for half a second would freeze the UI.
    assert stalls["solve"] < 0.5, stalls


@pytest.mark.parametrize("method", ["visual_hull", "convex", "space_carving", "graph_cut"])
def test_cancel_at_every_stage(tmp_path, empty_scene, method):
    scene = _photo_scene(tmp_path, cameras=8, size=(96, 72))
    opts = scene_io.Options(method=method, source="FOLDER", folder=str(tmp_path), resolution=40,
                            box="Reconstruction Box", method_options={"projection": "iterative"} if method == "convex" else {})
    job = _WatchedJob(scene, opts)
    assert _drive(job)[0] == FINISHED
    stages = [s for s in job.seen if s != "done"]
    device = json.loads(scene.volrecon.result[scene_io.REPORT_KEY])["device"]  # where "auto" ran it
    bpy.data.objects.remove(scene.volrecon.result)
    assert len(stages) >= 6, stages
    before = snapshot(scene)
    latencies = {}
    for stage in ["views"] + stages:
        job = _WatchedJob(scene, opts, cancel_at=stage)
        if stage == "views":  # Esc before the first view is read
            job.cancel()
            job.cancelled_at = time.perf_counter()
        assert _drive(job)[0] == CANCELLED, stage
        latencies[stage] = time.perf_counter() - job.cancelled_at
        assert snapshot(scene) == before and not scene.volrecon.result
    print(f"{method} on {device}: cancel latency per stage (ms): " + ", ".join(f"{s} {1000 * t:.0f}" for s, t in latencies.items()))
    assert max(latencies.values()) < CANCEL_WITHIN, latencies


CANCEL_WITHIN = 0.3  # seconds from Esc to the job's end, the scene as it was


@pytest.mark.parametrize("method", ["visual_hull", "convex", "space_carving", "graph_cut"])
def test_cancel_midway_through_long_stages(tmp_path, empty_scene, method):
    # Big enough that the photo-consistency, the cut, the sweeps and the optimisation each take
    # well over the allowance on the CPU: Esc lands halfway through each stage that does.
    scene = _photo_scene(tmp_path, cameras=12, size=(320, 240))
    opts = scene_io.Options(method=method, source="FOLDER", folder=str(tmp_path), resolution=96,
                            box="Reconstruction Box", method_options={"projection": "iterative"} if method == "convex" else {})
    job = _WatchedJob(scene, opts)
    assert _drive(job)[0] == FINISHED
    report = json.loads(scene.volrecon.result[scene_io.REPORT_KEY])
    seconds, device = report["seconds"], report["device"]
    bpy.data.objects.remove(scene.volrecon.result)
    long_stages = {s: t for s, t in seconds.items() if s not in ("total", "ground_truth") and t > CANCEL_WITHIN}
    before = snapshot(scene)
    latencies = {}
    for stage, took in long_stages.items():
        job = _WatchedJob(scene, opts, cancel_at=stage, cancel_after=min(took / 2, 5.0))
        assert _drive(job)[0] == CANCELLED, stage
        latencies[stage] = time.perf_counter() - job.cancelled_at
        assert snapshot(scene) == before and not scene.volrecon.result
    print(f"{method} at 96^3 on {device}: stages over {CANCEL_WITHIN} s: " + ", ".join(f"{s} {t:.2f} s" for s, t in long_stages.items())
          + "; cancel latency halfway through each (ms): " + ", ".join(f"{s} {1000 * t:.0f}" for s, t in latencies.items()))
    assert max(latencies.values(), default=0.0) < CANCEL_WITHIN, latencies


def test_undo_after_a_run_gives_back_the_scene(empty_scene):
    scene = scenes.build("sphere", cameras=6, size=(64, 48), samples=1)
    scene.volrecon.resolution = 32
    before = sorted(o.name for o in bpy.data.objects)
    bpy.ops.ed.undo_push(message="before reconstruct")
    assert bpy.ops.volrecon.reconstruct() == {"FINISHED"}
    assert scene.volrecon.result is not None
    bpy.ops.ed.undo_push(message="reconstructed")
    assert bpy.ops.ed.undo() == {"FINISHED"}
    scene = bpy.context.scene
    assert sorted(o.name for o in bpy.data.objects) == before and scene.volrecon.result is None
    assert bpy.ops.ed.redo() == {"FINISHED"}
    assert bpy.context.scene.volrecon.result is not None
    # And a run after undoing works on the restored scene.
    bpy.ops.ed.undo()
    assert bpy.ops.volrecon.reconstruct() == {"FINISHED"}


def test_mask_preview_shows_the_active_views_mask(tmp_path, empty_scene):
    scene = _photo_scene(tmp_path, cameras=4, size=(96, 72))
    scene.camera = scene.objects["Cam02"]
    image, name = scene_io.preview_mask(scene, scene_io.Options(source="FOLDER", folder=str(tmp_path)))
    assert name == "Cam02" and tuple(image.size) == (96, 72)
    px = np.empty(96 * 72 * 4, np.float32)
    image.pixels.foreach_get(px)
    shown = px.reshape(72, 96, 4)[::-1]
    mask = scene_io.folder_view(tmp_path, "Cam02", scene_io.Options(source="FOLDER", folder=str(tmp_path)))[1]
    # Background is dimmed to a fifth: the object is where the preview is bright.
    brightness = shown[..., :3].mean(axis=2)
    assert brightness[mask == 255].mean() > 3 * brightness[mask == 0].mean()
    assert bpy.ops.volrecon.preview_mask() == {"FINISHED"}  # the panel's button, with the scene's settings


def test_unwritable_kernel_cache_folder_falls_back(tmp_path):
    # A folder below a plain file cannot be made, whoever runs the test (root ignores permissions).
    blocker = tmp_path / "not a folder"
    blocker.write_text("")
    folder, warning = writable_folder(str(blocker / "cache"), "volrecon-test-cache")
    assert folder != str(blocker / "cache") and "cannot write the kernel cache folder" in warning
    assert writable_folder(str(tmp_path / "fine"), "x") == (str(tmp_path / "fine"), None)
