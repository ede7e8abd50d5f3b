"""Render the README's user-guide pictures headless from real runs of the three workflows:

    python3.11 dev.py python tools/user_guide_pictures.py [--out docs/guide]

1. tracked video: a keyframed camera's Movie Clip footage -> Footage views -> hull;
2. imported photogrammetry cameras: the real Middlebury dino written as a COLMAP text model,
   imported as Blender cameras with their photos as backgrounds -> Auto Box -> hull;
3. scene-authored test: the Suzanne sample scene's cameras rendered with Cycles -> convex fusion.

Each picture is one input view with its mask (background dimmed) beside the result, drawn by
Workbench from that view's camera. The numbers printed are the runs' reports.
"""

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "native")]

import bpy  # noqa: E402
from mathutils import Matrix  # noqa: E402
import numpy as np  # noqa: E402

import addon  # noqa: E402
from addon import scene_io  # noqa: E402
from sample_scenes import scenes  # noqa: E402

DINO = ROOT.parent / "shared" / "data" / "middlebury" / "dinoSparseRing"


def _overlay(img: np.ndarray, mask: np.ndarray) -> np.ndarray:
    m = (mask.astype(np.float32) / 255.0)[..., None]
    return img * (0.25 + 0.75 * m)


def _brightest(views) -> int:
    """The view whose object is best lit (the sample scenes have one sun)."""
    return int(np.argmax([img[mask == 255].mean() if np.any(mask == 255) else 0.0
                          for img, mask in zip(views.images, views.masks)]))


def _draw_result(scene, camera, size, folder: Path) -> np.ndarray:
    """The reconstruction alone, vertex-coloured, seen by ``camera`` (Workbench, transparent film)."""
    result = scene.volrecon.result
    hidden = [o for o in scene.objects if o != result and not o.hide_render and o.type != "CAMERA"]
    for o in hidden:
        o.hide_render = True
    r = scene.render
    saved = (r.engine, scene.camera, r.resolution_x, r.resolution_y, r.film_transparent, r.filepath)
    try:
        r.engine = "BLENDER_WORKBENCH"
        scene.display.shading.light = "STUDIO"
        scene.display.shading.color_type = "VERTEX"
        scene.camera = camera
        r.resolution_x, r.resolution_y, r.resolution_percentage = *size, 100
        r.film_transparent = True
        r.image_settings.file_format, r.image_settings.color_mode = "PNG", "RGBA"
        r.filepath = str(folder / "result.png")
        bpy.ops.render.render(write_still=True, scene=scene.name)
        from volrecon.formats import read_image

        rgba = read_image(r.filepath)
    finally:
        r.engine, scene.camera, r.resolution_x, r.resolution_y, r.film_transparent, r.filepath = saved
        for o in hidden:
            o.hide_render = False
    grey = np.full(rgba.shape[:2] + (3,), 0.18, np.float32)
    return rgba[..., :3] * rgba[..., 3:] + grey * (1 - rgba[..., 3:])


def _save(path: Path, left: np.ndarray, right: np.ndarray) -> None:
    from skimage import io
    from skimage.transform import resize

    h = 300
    panels = [resize(p, (h, round(p.shape[1] * h / p.shape[0]), 3), anti_aliasing=True) for p in (left, right)]
    gap = np.ones((h, 8, 3))
    io.imsave(path, (np.clip(np.concatenate([panels[0], gap, panels[1]], axis=1), 0, 1) * 255).astype(np.uint8),
              check_contrast=False)
    print(f"  picture: {path}")


def _report_line(name, report):
    m = report["metrics"]
    print(f"{name}: {report['method']} {report['views']} views, grid {report['grid']}, {report['mesh']['faces']} faces, "
          f"silhouette IoU min {m['silhouette_iou_min']:.3f} mean {m['silhouette_iou_mean']:.3f}, "
          f"{report['seconds']['total']:.1f} s on {report['device']}")


def tracked_video(out: Path, work: Path) -> None:
    scene, cam, clip = scenes.build_tracked_shot(work / "footage", frames=24, size=(320, 240), samples=4)
    opts = scene_io.Options(source="FOOTAGE", mask_mode="ALPHA", frame_step=1, box="Reconstruction Box",
                            resolution=160)
    views = scene_io.gather_views(scene, opts)
    obj, report = scene_io.reconstruct_scene(scene, opts)
    _report_line("tracked video", report)
    i = _brightest(views)
    scene.frame_set(scene.frame_start + i)
    _save(out / "tracked_video.png", _overlay(views.images[i], views.masks[i]), _draw_result(scene, cam, (320, 240), work))


def photogrammetry_cameras(out: Path, work: Path) -> None:
    import volrecon as vr
    from volrecon.formats import save_colmap

    scenes._clear()
    scene = bpy.context.scene
    model = save_colmap(vr.load_views(DINO), work / "dino colmap")
    cams = scene_io.import_camera_model(scene, model)
    opts = scene_io.Options(source="BACKGROUND", mask_mode="MASK_FILE", resolution=160)
    box, _ = scene_io.auto_box_object(scene, opts)
    opts.box = box.name
    views = scene_io.gather_views(scene, opts)
    obj, report = scene_io.reconstruct_scene(scene, opts)
    _report_line("imported COLMAP cameras (Middlebury dino)", report)
    _save(out / "photogrammetry_cameras.png", _overlay(views.images[2], views.masks[2]),
          _draw_result(scene, cams[2], (640, 480), work))


def scene_authored(out: Path, work: Path) -> None:
    scene = scenes.build("suzanne", cameras=24, size=(320, 240), samples=8)
    opts = scene_io.Options(method="convex", method_options={"projection": "iterative"}, box="Reconstruction Box", resolution=128)
    views = scene_io.gather_views(scene, opts)
    obj, report = scene_io.reconstruct_scene(scene, opts)
    _report_line("scene-authored test (Suzanne)", report)
    i = _brightest(views)
    _save(out / "scene_authored.png", _overlay(views.images[i], views.masks[i]),
          _draw_result(scene, scene.objects[views.names[i]], (320, 240), work))


def main(argv) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "docs" / "guide"))
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    addon.register()
    with tempfile.TemporaryDirectory(prefix="volrecon_guide_") as tmp:
        for workflow in (tracked_video, photogrammetry_cameras, scene_authored):
            work = Path(tmp) / workflow.__name__
            work.mkdir()
            workflow(out, work)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
