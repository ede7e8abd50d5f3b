"""The texture: an atlas of the mesh, texels placed on its faces by the kernels as by numpy, a bake
that agrees with the vertex colours and the photos, and the glTF and OBJ files that carry it."""

import json
import struct
import subprocess
import sys

import numpy as np
import pytest

import volrecon as vr
from volrecon import mesh, texture
from volrecon.device import resolve_device
from volrecon.errors import InputError
from volrecon.formats import gltf
from volrecon.synthetic import make_scene

from ..conftest import HOST


@pytest.fixture(scope="module")
def cup():
    views = make_scene("cup", views=16, size=(200, 150), device=HOST)
    return views, vr.reconstruct(views, resolution=48, device=HOST, faces=3000)


@pytest.mark.parametrize("piece_faces", [None, 400])
def test_the_atlas_keeps_the_faces_and_packs_them_into_the_square(cup, monkeypatch, piece_faces):
    """Whole, and cut into pieces of 400 faces that xatlas charts apart and packs together: the
    same triangles, UVs in the square, and no chart lying over another."""
    _, res = cup
    if piece_faces is not None:
        monkeypatch.setattr(texture, "ATLAS_PIECE_FACES", piece_faces)
        assert len(texture._atlas_pieces(res.vertices, res.faces)) >= 8
    atlas = texture.uv_atlas(res.vertices, res.faces, size=512)
    assert len(atlas.faces) == len(res.faces) and len(atlas.vertices) >= len(res.vertices)
    np.testing.assert_array_equal(atlas.vertices, res.vertices[atlas.source_vertex])
    # The same triangles, corner for corner.
    np.testing.assert_array_equal(atlas.source_vertex[atlas.faces], res.faces)
    assert atlas.uvs.min() >= 0 and atlas.uvs.max() <= 1 and atlas.uvs.max() > 0.9
    # Charts lying over each other would cover fewer texels than their area.
    a, b, c = (atlas.uvs[atlas.faces[:, i]].astype(np.float64) for i in range(3))
    area = 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])).sum()
    _, _, covered = texture.reference_texel_points(atlas)
    assert covered.sum() > 0.9 * area * 512 ** 2


def test_texels_land_on_their_faces_as_numpy_places_them(device, cup):
    _, res = cup
    atlas = texture.uv_atlas(res.vertices, res.faces, size=256)
    points, normals, covered = texture.texel_points(atlas, resolve_device(device))
    want_points, want_normals, want_covered = texture.reference_texel_points(atlas)
    assert 0.3 < covered.mean() < 0.95
    # A texel centre on an edge between two faces may go to either; nothing else differs.
    assert np.mean(covered == want_covered) > 0.999
    both = covered & want_covered
    np.testing.assert_allclose(points[both], want_points[both], atol=1e-5)
    same_normal = np.all(np.abs(normals[both] - want_normals[both]) < 1e-4, axis=1)
    assert same_normal.mean() > 0.99


def test_the_bake_agrees_with_the_vertex_colours_and_the_photos(cup):
    views, _ = cup
    res = vr.reconstruct(views, resolution=48, device=HOST, faces=3000, texture=512)
    assert res.texture.shape == (512, 512, 3) and res.uvs.shape == (len(res.vertices), 2)
    assert res.colors is not None and len(res.colors) == len(res.vertices)
    t = res.report["texture"]
    assert t["size"] == 512 and 0.3 < t["coverage"] < 0.95 and "texture" in res.report["seconds"]
    at_vertices = texture.sample_texture(res.texture, res.uvs)
    assert np.abs(at_vertices - res.colors).mean() < 0.03
    # Drawn back into a view, the texture matches the photo where the mesh is seen.
    dev = resolve_device(HOST)
    atlas = texture.Atlas(res.vertices, res.faces, res.uvs, np.arange(len(res.vertices)), 512)
    points, normals, covered = texture.texel_points(atlas, dev)
    P = views.projection_matrices()[0]
    q = points[covered] @ P[:, :3].T + P[:, 3]
    u, y = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
    facing = np.einsum("ij,ij->i", normals[covered], views.camera_centers()[0] - points[covered]) > 0
    maps = mesh.depth_buffers(views, res.vertices, res.faces, dev)
    h, w = maps[0].shape
    ok = facing & (u >= 0) & (y >= 0) & (u < w) & (y < h)
    ok[ok] &= q[ok, 2] <= maps[0][y[ok].astype(int), u[ok].astype(int)] + 0.5 * res.report["voxel_size"]
    photo = views.images[0][y[ok].astype(int), u[ok].astype(int)]
    assert ok.sum() > 5000 and np.abs(res.texture.reshape(-1, 3)[covered][ok] - photo).mean() < 0.06


def _glb_chunks(path):
    data = path.read_bytes()
    magic, version, total = struct.unpack_from("<III", data, 0)
    n_json, kind = struct.unpack_from("<II", data, 12)
    doc = json.loads(data[20:20 + n_json])
    n_bin, kind_bin = struct.unpack_from("<II", data, 20 + n_json)
    return magic, version, total, len(data), kind, kind_bin, doc, data[28 + n_json:28 + n_json + n_bin]


def test_the_glb_and_the_obj_hold_the_mesh_and_its_texture(cup, tmp_path):
    views, _ = cup
    res = vr.reconstruct(views, resolution=48, device=HOST, faces=2000, texture=256)
    path = gltf.write_glb(tmp_path / "m.glb", res.vertices, res.faces, uvs=res.uvs, texture=res.texture)
    magic, version, total, size, kind, kind_bin, doc, binary = _glb_chunks(path)
    assert (magic, version, total, kind, kind_bin) == (gltf.GLB_MAGIC, 2, size, gltf.CHUNK_JSON, gltf.CHUNK_BIN)
    prim = doc["meshes"][0]["primitives"][0]
    pos = doc["accessors"][prim["attributes"]["POSITION"]]
    view = doc["bufferViews"][pos["bufferView"]]
    got = np.frombuffer(binary[view["byteOffset"]:view["byteOffset"] + view["byteLength"]], np.float32).reshape(-1, 3)
    np.testing.assert_array_equal(got, np.stack([res.vertices[:, 0], res.vertices[:, 2], -res.vertices[:, 1]], 1))
    assert doc["accessors"][prim["indices"]]["count"] == 3 * len(res.faces)
    assert doc["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"] == {"index": 0}
    image = doc["bufferViews"][doc["images"][0]["bufferView"]]
    assert binary[image["byteOffset"]:image["byteOffset"] + 8] == b"\x89PNG\r\n\x1a\n"
    obj = gltf.write_obj(tmp_path / "m.obj", res.vertices, res.faces, uvs=res.uvs, texture=res.texture)
    lines = obj.read_text().splitlines()
    assert sum(line.startswith("f ") for line in lines) == len(res.faces)
    assert (tmp_path / "m.mtl").read_text().strip().endswith("map_Kd m.png") and (tmp_path / "m.png").is_file()
    vt = np.array([[float(x) for x in line.split()[1:]] for line in lines if line.startswith("vt ")])
    np.testing.assert_allclose(vt[:, 1], 1 - res.uvs[:, 1], atol=1e-6)


def test_the_command_line_writes_a_textured_glb(tmp_path):
    out = tmp_path / "m.glb"
    subprocess.run([sys.executable, "-m", "volrecon", "reconstruct", "sample:sphere", "--resolution", "32",
                    "--device", HOST, "--faces", "800", "--texture", "256", "--out", str(out), "--quiet"],
                   check=True, capture_output=True)
    doc = _glb_chunks(out)[6]
    assert "TEXCOORD_0" in doc["meshes"][0]["primitives"][0]["attributes"] and doc["images"]
    bad = subprocess.run([sys.executable, "-m", "volrecon", "reconstruct", "sample:sphere", "--out",
                          str(tmp_path / "m.obj")], capture_output=True, text=True)
    assert bad.returncode != 0 and "--texture" in bad.stderr


@pytest.mark.parametrize("size", [100, 0, True, 16384])
def test_texture_sizes_outside_the_list_are_refused(cup, size):
    views, _ = cup
    with pytest.raises(InputError, match="texture must be one of"):
        vr.reconstruct(views, resolution=24, device=HOST, texture=size)


def test_a_brighter_photo_is_evened_out_before_the_bake(cup):
    """Six of the sixteen photos 1.3 times brighter: their gains come out 1.3 times the others',
    and the texture baked with the exposures evened out stays nearer the one from the true photos
    than a bake without."""
    views, res = cup
    dev = resolve_device(HOST)
    bright = vr.ViewSet(K=views.K, world_to_cam=views.world_to_cam, masks=views.masks,
                        images=[im * (1.3 if i < 6 else 1.0) for i, im in enumerate(views.images)],
                        bbox=views.box_to_world, names=views.names)
    atlas = texture.uv_atlas(res.vertices, res.faces, size=256)
    maps, depth = mesh.depth_buffers(views, atlas.vertices, atlas.faces, dev, keep_on_device=True)
    normals = mesh.vertex_normals(atlas.vertices, atlas.faces)
    tol = 1.5 * res.report["voxel_size"]
    gains = texture.exposure_gains(bright, atlas.vertices, normals, maps, depth_tolerance=tol)
    ratio = gains[:6].mean(axis=0) / gains[6:].mean(axis=0)
    np.testing.assert_allclose(ratio, 1.3, rtol=0.03)
    # From the true photos the gains stay near 1. The hull's misplaced surface shows each view a
    # different point of the cup; the first fit alone put one view 6-10 % off here (at 40^3-64^3),
    # the second, without the points the views disagree on, within 0.4 %.
    assert np.all(np.abs(texture.exposure_gains(views, atlas.vertices, normals, maps, depth_tolerance=tol) - 1) < 0.02)
    true, _ = texture.bake(views, atlas, depth, dev, depth_tolerance=tol)
    plain, _ = texture.bake(bright, atlas, depth, dev, depth_tolerance=tol)
    evened, report = texture.bake(bright, atlas, depth, dev, depth_tolerance=tol, depth_maps=maps)
    assert report["exposure_gain_range"][1] / report["exposure_gain_range"][0] > 1.2
    # Evened, the texture keeps the others' exposure (the gains' geometric mean is 1, so a little over it).
    scale = np.median(evened / np.maximum(true, 1e-3))
    assert np.abs(evened / scale - true).mean() < 0.5 * np.abs(plain / np.median(plain / np.maximum(true, 1e-3)) - true).mean()


def test_padding_gives_the_texels_beside_a_chart_its_colour():
    """The fill around the charts: covered texels untouched, those within two texels of a chart
    take its colour (not the other chart's, not the background), none leaves the charts' range."""
    from scipy.ndimage import binary_dilation

    tex = np.zeros((64, 64, 3), np.float32)
    covered = np.zeros((64, 64), bool)
    red, blue = (slice(8, 20), slice(8, 20)), (slice(40, 56), slice(30, 60))
    covered[red], covered[blue] = True, True
    tex[red], tex[blue] = (0.9, 0.1, 0.1), (0.1, 0.2, 0.8)
    padded = texture._pad(tex, covered)
    np.testing.assert_array_equal(padded[covered], tex[covered])
    for chart, colour in ((red, (0.9, 0.1, 0.1)), (blue, (0.1, 0.2, 0.8))):
        inside = np.zeros_like(covered)
        inside[chart] = True
        ring = binary_dilation(inside, iterations=2) & ~inside
        np.testing.assert_allclose(padded[ring], np.broadcast_to(colour, (ring.sum(), 3)), atol=1e-6)
    assert padded.min() >= 0.1 - 1e-6 and padded.max() <= 0.9 + 1e-6
