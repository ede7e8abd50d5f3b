"""Issue 19: the textured result drawn into views it was not baked from, against their photos
(PSNR), beside the same for its vertex colours; and the texture stage's seconds.

    python3.11 dev.py python bench/texture_psnr.py OUT.json [--texture 4096] [--faces 50000] [--device cpu]

Cases: the NeRF lego (baked from its 100 training views, judged on its 20 test views) and the
synthetic cup and torus (baked from 36 views in four rings, judged on those of 20 in four rings that
stand where no baked camera does); with --blender the Blender sample scenes (Suzanne and the
sphere, Cycles renders from 32 cameras, every fourth held out).
A view is drawn from the mesh's depth buffer: each pixel's surface point, the triangle it lies on
(the nearest, exact), its barycentric weights; then the UVs (texture) or the vertex colours are
interpolated there. PSNR is over the pixels the object's mask and the drawing share (sRGB in
[0, 1], as stored)."""
import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

import volrecon as vr
from volrecon import mesh, metrics, texture
from volrecon.device import resolve_device
from volrecon.synthetic import make_scene

# The GPU machine gets no ../shared: a carried copy of the lego is named by VOLRECON_LEGO.
LEGO = Path(os.environ.get("VOLRECON_LEGO", Path(__file__).resolve().parents[2] / "shared" / "data" / "nerf_synthetic"
                          / "lego_400"))


def _barycentric(p, a, b, c):
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = np.where(np.abs(d00 * d11 - d01 * d01) > 1e-30, d00 * d11 - d01 * d01, 1.0)
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    return np.stack([1 - w1 - w2, w1, w2], axis=1)


def draw(res, view_set, device):
    """Per view (pixels, texture colours, vertex colours) where the mesh is drawn."""
    from scipy.spatial import cKDTree

    depths = mesh.depth_buffers(view_set, res.vertices, res.faces, device)
    v = res.vertices.astype(np.float64)
    a, b, c = v[res.faces[:, 0]], v[res.faces[:, 1]], v[res.faces[:, 2]]
    tree = cKDTree((a + b + c) / 3)
    out = []
    for i, depth in enumerate(depths):
        ys, xs = np.nonzero(np.isfinite(depth))
        K, E = view_set.K[i], view_set.world_to_cam[i]
        rays = np.linalg.inv(K) @ np.stack([xs + 0.5, ys + 0.5, np.ones(len(xs))])
        cam_points = rays.T * depth[ys, xs][:, None]
        p = (cam_points - E[:3, 3]) @ E[:3, :3]  # world = R^T (x - t)
        _, near = tree.query(p, k=8)
        best, best_d = near[:, 0].copy(), np.full(len(p), np.inf)
        for j in range(near.shape[1]):
            t = near[:, j]
            q = metrics._closest_on_triangles(p, a[t], b[t], c[t])
            d = np.linalg.norm(q - p, axis=1)
            better = d < best_d
            best[better], best_d[better] = t[better], d[better]
        w = np.clip(_barycentric(p, a[best], b[best], c[best]), 0, 1)
        w /= w.sum(1, keepdims=True)
        f = res.faces[best]
        uv = (w[:, :, None] * res.uvs[f]).sum(1)
        colours = (w[:, :, None] * res.colors[f]).sum(1)
        out.append((ys, xs, texture.sample_texture(res.texture, uv), colours))
    return out


def psnr(err2: float) -> float:
    return float(10 * np.log10(1.0 / max(err2, 1e-12)))


def judge(res, held_out, device) -> dict:
    se_t = se_v = n = 0.0
    for i, (ys, xs, tex, vc) in enumerate(draw(res, held_out, device)):
        inside = held_out.masks[i][ys, xs] == 255
        photo = held_out.images[i][ys[inside], xs[inside]]
        se_t += float(((tex[inside] - photo) ** 2).sum())
        se_v += float(((vc[inside] - photo) ** 2).sum())
        n += 3 * int(inside.sum())
    return {"psnr_texture": psnr(se_t / n), "psnr_vertex_colours": psnr(se_v / n), "pixels": int(n // 3)}


def subset(views, chosen, box=None):
    chosen = list(chosen)
    return vr.ViewSet(K=views.K[chosen], world_to_cam=views.world_to_cam[chosen],
                      masks=[views.masks[i] for i in chosen], images=[views.images[i] for i in chosen],
                      bbox=views.box_to_world if box is None else box, names=[views.names[i] for i in chosen])


def unseen(baked, candidates):
    """The candidate views whose cameras stand where none of the baked ones does."""
    far = [i for i, c in enumerate(candidates.camera_centers())
           if np.linalg.norm(baked.camera_centers() - c, axis=1).min() > 1e-3]
    return subset(candidates, far, baked.box_to_world)


def blender_cases(size):
    """The Blender sample scenes rendered with Cycles from 32 cameras: every fourth held out."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import bpy  # noqa: F401 (pip bpy: the Blender tier's)
    import addon
    from addon import scene_io
    from sample_scenes import scenes

    addon.register()  # the scenes keep the add-on's settings

    for name in ("suzanne", "sphere"):
        scene = scenes.build(name, cameras=32, size=size, samples=8)
        views = scene_io.gather_views(scene, scene_io.Options(source="RENDER", box="Reconstruction Box"))
        held = [i for i in range(len(views)) if i % 4 == 3]
        yield f"blender:{name}", subset(views, [i for i in range(len(views)) if i % 4 != 3]), subset(views, held)


def cases(views: int, size, device="cpu"):
    if LEGO.exists():
        yield "lego", vr.load_views(LEGO), vr.load_views(LEGO, split="test")
    for scene in ("cup", "torus"):
        baked = make_scene(scene, views=views, size=size, device=device)
        # Four rings of five: azimuths of 72 degrees, most of them between the baked ring's.
        yield scene, baked, unseen(baked, make_scene(scene, views=20, size=size, device=device))


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("json")
    p.add_argument("--texture", type=int, default=4096)
    p.add_argument("--faces", type=int, default=50000)
    p.add_argument("--resolution", type=int, default=192)
    p.add_argument("--device", default="cpu")
    p.add_argument("--keep-exposure", action="store_true", help="bake from the photos as they are (no gains)")
    p.add_argument("--blender", action="store_true", help="the Blender sample scenes instead (needs pip bpy)")
    args = p.parse_args()
    if args.keep_exposure:
        texture.EVEN_EXPOSURE_FROM = float("inf")
    dev = resolve_device(args.device)
    rows = []
    for name, baked, held in (blender_cases((320, 240)) if args.blender else cases(36, (640, 480), args.device)):
        t0 = time.perf_counter()
        res = vr.reconstruct(baked, resolution=args.resolution, device=args.device, faces=args.faces,
                             texture=args.texture)
        row = {"case": name, "views_baked": len(baked), "views_judged": len(held), "grid": res.report["grid"],
               "faces": len(res.faces), "texture": args.texture,
               "texture_seconds": round(res.report["seconds"]["texture"], 3),
               "total_seconds": round(res.report["seconds"]["total"], 3),
               "coverage": round(res.report["texture"]["coverage"], 4),
               "exposure_gain_range": res.report["texture"].get("exposure_gain_range"),
               "exposure_evened": not args.keep_exposure, **judge(res, held, dev),
               "wall_seconds": round(time.perf_counter() - t0, 1)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    Path(args.json).write_text(json.dumps({"device": dev.description, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
