"""Every camera format on data its own writer made: pycolmap for COLMAP's text and binary models,
OpenCV for distortion and projection matrices, and files laid out as each tool's documentation
says for the others (written here from that documentation, not from the loader). Each is checked
by reprojection against the format's own projection and by the hull's silhouettes."""

import json
import xml.etree.ElementTree as ET

import cv2  # requirements.txt: the independent reference for distortion and projection matrices
import numpy as np
import pycolmap  # requirements.txt: COLMAP's own writer and projection
import pytest

import volrecon as vr
from volrecon.formats import read_camera_model
from volrecon.formats.distortion import Distortion, undistort_view

from ..conftest import HOST, LEGO


OPENCV_TERMS = np.array([-0.12, 0.05, 0.002, -0.001])  # k1 k2 p1 p2


@pytest.fixture(scope="module")
def scene():
    return vr.load_views("sample:cup", views=10, size=(160, 120), device=HOST)


def _box_points(views, n=400, seed=0):
    lo, hi = views.box_corners().min(0), views.box_corners().max(0)
    return lo + np.random.default_rng(seed).random((n, 3)) * (hi - lo)


def _surface_points(views, n):
    """Points on the object's surface, as a structure-from-motion cloud has them."""
    vertices = views.ground_truth.mesh()[0]
    return vertices[np.random.default_rng(1).choice(len(vertices), n, replace=False)]


def _ours(shot, points):
    """A shot's projection as the loader understood it: pinhole K after its distortion."""
    cam = points @ shot.world_to_cam[:3, :3].T + shot.world_to_cam[:3, 3]
    x, y = cam[:, 0] / cam[:, 2], cam[:, 1] / cam[:, 2]
    if shot.distortion is not None:
        x, y = shot.distortion.apply(x, y)
    K = shot.K
    return np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=1)


def _cv_camera(K):
    """OpenCV's K: its pixel centres are at whole numbers, ours at +0.5."""
    Kc = np.array(K, np.float64)
    Kc[0, 2] -= 0.5
    Kc[1, 2] -= 0.5
    return Kc


def _distorted(image, K, terms, *, nearest):
    """What a lens with OpenCV's ``terms`` would have photographed: each distorted pixel takes the
    pinhole image where OpenCV's undistortPoints puts it."""
    h, w = image.shape[:2]
    Kc = _cv_camera(K)
    grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(grid, Kc, terms, P=Kc).reshape(h, w, 2).astype(np.float32)
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.remap(image, und[..., 0], und[..., 1], interp, borderMode=cv2.BORDER_REPLICATE)


def _write_photos(folder, views, names, *, terms=None, masks_as="alpha"):
    """Photos (RGBA when the masks ride in the alpha), distorted by ``terms`` when given."""
    from skimage import io

    folder.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(names):
        rgb, mask = views.images[i].astype(np.float32), views.masks[i]
        if terms is not None:
            rgb = _distorted(rgb, views.K[i], terms, nearest=False)
            mask = _distorted(mask, views.K[i], terms, nearest=True)
        img8 = np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)
        if masks_as == "alpha":
            img8 = np.dstack([img8, mask])
        io.imsave(folder / name, img8, check_contrast=False)
        if masks_as not in ("alpha", None):
            (folder.parent / masks_as).mkdir(exist_ok=True)
            io.imsave(folder.parent / masks_as / f"{name}.png", mask, check_contrast=False)


def _masks_agree(loaded, views, *, tolerance):
    """Share of known pixels whose mask disagrees with the pinhole truth, worst view."""
    worst = 0.0
    for a, b in zip(loaded.masks, views.masks):
        known = (a != 128) & (b != 128)
        worst = max(worst, float(np.mean((a != b)[known])))
    assert worst <= tolerance, worst
    return worst


def _hull_silhouettes(views):
    run = vr.reconstruct(views, resolution=48, device=HOST, colors=False)
    m = run.report["metrics"]
    print(f"  hull 48^3: silhouette IoU min {m['silhouette_iou_min']:.4f}, mean {m['silhouette_iou_mean']:.4f}")
    return m["silhouette_iou_min"]


# ---------------------------------------------------------------- distortion itself


def test_distortion_model_matches_opencv_projection():
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform(-0.5, 0.5, (300, 2)), np.ones((300, 1)) * 2.0], axis=1)
    K = np.array([[300.0, 0, 161.0], [0, 290.0, 118.0], [0, 0, 1]])
    terms = np.array([-0.2, 0.07, 0.003, -0.002, 0.01])  # k1 k2 p1 p2 k3
    expected, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), _cv_camera(K), terms)
    d = Distortion.of(k=(terms[0], terms[1], terms[4]), p1=terms[2], p2=terms[3])
    x, y = d.apply(pts[:, 0] / pts[:, 2], pts[:, 1] / pts[:, 2])
    ours = np.stack([K[0, 0] * x + K[0, 2], K[1, 1] * y + K[1, 2]], 1)
    np.testing.assert_allclose(ours, expected.reshape(-1, 2) + 0.5, atol=1e-9)


def test_undistortion_matches_opencv(scene):
    K, photo = scene.K[0], scene.images[0]
    bent = _distorted(photo, K, OPENCV_TERMS, nearest=False)
    ours, _ = undistort_view(K, Distortion.of(k=OPENCV_TERMS[:2], p1=OPENCV_TERMS[2], p2=OPENCV_TERMS[3]), bent,
                             np.full(photo.shape[:2], 255, np.uint8))
    theirs = cv2.undistort(bent, _cv_camera(K), OPENCV_TERMS)
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(ours[inner] - theirs[inner]).mean() < 2e-3


# ---------------------------------------------------------------- COLMAP (pycolmap writes it)


def _pycolmap_model(views, folder, *, binary, model="OPENCV", terms=OPENCV_TERMS, points=True):
    rec = pycolmap.Reconstruction()
    names = [f"{n}.jpg" for n in views.names]
    for i, name in enumerate(names):
        (fx, _, cx), (_, fy, cy) = views.K[i][0], views.K[i][1]
        params = [fx, fy, cx, cy, *terms] if model == "OPENCV" else [fx, fy, cx, cy]
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=views.image_sizes[i][0],
                                                        height=views.image_sizes[i][1], params=params,
                                                        camera_id=i + 1))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=i + 1, image_id=i + 1),
                                         pycolmap.Rigid3d(views.world_to_cam[i][:3, :4]))
    if points:
        for p in _box_points(views, 60, seed=5):
            rec.add_point3D(p, pycolmap.Track())
    model_dir = folder / "sparse" / "0"
    model_dir.mkdir(parents=True)
    (rec.write_binary if binary else rec.write_text)(str(model_dir))
    return rec, names


@pytest.mark.parametrize("binary", [True, False], ids=["binary", "text"])
def test_colmap_model_written_by_pycolmap(tmp_path, scene, binary):
    rec, names = _pycolmap_model(scene, tmp_path, binary=binary)
    _write_photos(tmp_path / "images", scene, names, terms=OPENCV_TERMS, masks_as="masks")
    model = read_camera_model(tmp_path)
    assert model.format == f"COLMAP ({'binary' if binary else 'text'})" and [s.name for s in model.shots] == names
    pts = _box_points(scene)
    worst = 0.0
    for shot, image in zip(model.shots, sorted(rec.images.values(), key=lambda im: im.image_id)):
        cam_pts = pts @ image.cam_from_world().matrix()[:, :3].T + image.cam_from_world().matrix()[:, 3]
        worst = max(worst, np.abs(_ours(shot, pts) - rec.cameras[image.camera_id].img_from_cam(cam_pts)).max())
    assert worst < 1e-6
    views = vr.load_views(tmp_path, device=HOST)
    _masks_agree(views, scene, tolerance=0.02)
    assert _hull_silhouettes(views) > 0.9
    lo, hi = views.box_corners().min(0), views.box_corners().max(0)
    assert np.all(lo < scene.box_corners().mean(0)) and np.all(hi > scene.box_corners().mean(0))


def test_colmap_model_without_points_gets_a_box_that_holds_the_object(tmp_path, scene):
    _pycolmap_model(scene, tmp_path, binary=True, model="PINHOLE", points=False)
    _write_photos(tmp_path / "images", scene, [f"{n}.jpg" for n in scene.names], masks_as="masks")
    views = vr.load_views(tmp_path, device=HOST)
    run = vr.reconstruct(views, resolution=48, device=HOST, colors=False)
    assert run.report["metrics"]["silhouette_iou_min"] > 0.9  # the box cuts nothing off


def test_colmap_fisheye_is_refused_naming_the_model(tmp_path, scene):
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="OPENCV_FISHEYE", width=160, height=120,
                                                    params=[100, 100, 80, 60, 0.1, 0, 0, 0], camera_id=1))
    (tmp_path / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(tmp_path / "sparse" / "0"))
    with pytest.raises(vr.InputError, match="OPENCV_FISHEYE"):
        vr.load_views(tmp_path)


# ---------------------------------------------------------------- transforms.json (the lego's own files)


def test_lego_loads_straight_from_its_folder():
    views = vr.load_views(LEGO)
    assert len(views) == 100 and views.images is not None
    np.testing.assert_allclose(views.box_to_world, np.diag([1.5, 1.5, 1.5, 1.0]))


def test_transforms_with_pixel_intrinsics_and_distortion(tmp_path):
    """The lego's test views rewritten as instant-ngp and nerfstudio write them (fl_x, cx, ...,
    OPENCV distortion, file_path without extension): the same cameras, the masks undistorted."""
    from skimage import io

    original = vr.load_views(LEGO, split="test")
    meta = json.loads((LEGO / "transforms_test.json").read_text())
    w = h = 400
    f = 0.5 * w / np.tan(0.5 * meta["camera_angle_x"])
    out = {"fl_x": f, "fl_y": f, "cx": w / 2, "cy": h / 2, "w": w, "h": h, "camera_model": "OPENCV",
           "k1": OPENCV_TERMS[0], "k2": OPENCV_TERMS[1], "p1": OPENCV_TERMS[2], "p2": OPENCV_TERMS[3],
           "frames": []}
    (tmp_path / "images").mkdir()
    for i, frame in enumerate(meta["frames"][:6]):
        rgba = io.imread(LEGO / (frame["file_path"] + ".png")).astype(np.float32) / 255
        bent = _distorted(rgba, original.K[i], OPENCV_TERMS, nearest=False)
        io.imsave(tmp_path / "images" / f"f{i}.png", np.round(bent * 255).astype(np.uint8), check_contrast=False)
        out["frames"].append({"file_path": f"images/f{i}", "transform_matrix": frame["transform_matrix"]})
    (tmp_path / "transforms.json").write_text(json.dumps(out))
    model = read_camera_model(tmp_path)
    for shot, K, E in zip(model.shots, original.K, original.world_to_cam):
        np.testing.assert_allclose(shot.K, K, atol=1e-9)
        np.testing.assert_allclose(shot.world_to_cam, E, atol=1e-9)
    views = vr.load_views(tmp_path, device=HOST)
    subset = [original.masks[i] for i in range(6)]
    for a, b in zip(views.masks, subset):
        known = (a != 128) & (b != 128)
        assert np.mean((a != b)[known]) < 0.01


def test_ngp_aabb_scale_box_and_fisheye_refusal(tmp_path):
    meta = json.loads((LEGO / "transforms_test.json").read_text())
    meta["frames"] = [{**fr, "file_path": str(LEGO / fr["file_path"])} for fr in meta["frames"][:3]]
    meta["aabb_scale"] = 1
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    model = read_camera_model(tmp_path)
    lo, hi = model.bounds
    np.testing.assert_allclose(hi, -lo)
    np.testing.assert_allclose(hi, 0.5 / 0.33)  # instant-ngp's unit cube at its default scale
    meta["camera_model"] = "OPENCV_FISHEYE"
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(vr.InputError, match="OPENCV_FISHEYE"):
        read_camera_model(tmp_path)


# ---------------------------------------------------------------- IDR / NeuS (cameras.npz)


def test_idr_cameras_npz(tmp_path, scene):
    from skimage import io

    (tmp_path / "image").mkdir()
    (tmp_path / "mask").mkdir()
    centre = scene.box_corners().mean(0)
    radius = np.linalg.norm(scene.box_corners()[0] - centre)
    arrays = {}
    for i in range(len(scene)):
        K4 = np.eye(4)
        K4[:3, :3] = scene.K[i]
        arrays[f"world_mat_{i}"] = K4 @ scene.world_to_cam[i] * 3.7  # a projection is known up to scale
        S = np.diag([radius, radius, radius, 1.0])
        S[:3, 3] = centre
        arrays[f"scale_mat_{i}"] = S
        io.imsave(tmp_path / "image" / f"{i:06d}.png", np.round(scene.images[i] * 255).astype(np.uint8),
                  check_contrast=False)
        io.imsave(tmp_path / "mask" / f"{i:03d}.png", np.dstack([scene.masks[i]] * 3), check_contrast=False)
    np.savez(tmp_path / "cameras_sphere.npz", **arrays)
    model = read_camera_model(tmp_path)
    for i, shot in enumerate(model.shots):
        K_cv, R_cv, c_cv = cv2.decomposeProjectionMatrix(arrays[f"world_mat_{i}"][:3])[:3]
        np.testing.assert_allclose(shot.K, K_cv / K_cv[2, 2], atol=1e-6)
        np.testing.assert_allclose(shot.world_to_cam[:3, :3], R_cv, atol=1e-9)
        np.testing.assert_allclose(-shot.world_to_cam[:3, :3].T @ shot.world_to_cam[:3, 3],
                                   (c_cv[:3] / c_cv[3]).ravel(), atol=1e-7)
    views = vr.load_views(tmp_path, device=HOST)
    np.testing.assert_array_equal(views.masks[4], scene.masks[4])
    assert _hull_silhouettes(views) > 0.95


# ---------------------------------------------------------------- Meshroom (cameras.sfm)


def _sfm(views, names, *, version, terms=(0.0, 0.0, 0.0)):
    """An SfMData JSON as AliceVision's saveJSON lays it out: Eigen matrices element by element in
    storage (column) order, string numbers, the intrinsic's focal and principal point as the
    file version stores them."""
    doc = {"version": [str(x) for x in version], "views": [], "intrinsics": [], "poses": [], "structure": []}
    for i, name in enumerate(names):
        K, E = views.K[i], views.world_to_cam[i]
        w, h = views.image_sizes[i]
        it = {"intrinsicId": str(100 + i), "width": str(w), "height": str(h), "type": "radial3",
              "distortionParams": [str(t) for t in terms]}
        if tuple(version) < (1, 2, 0):
            it["pxFocalLength"] = str(K[0, 0])
            it["principalPoint"] = [str(K[0, 2]), str(K[1, 2])]
        else:
            it.update(sensorWidth="36", focalLength=str(K[0, 0] * 36 / w), pixelRatio=str(K[1, 1] / K[0, 0]),
                      principalPoint=[str(K[0, 2] - w / 2), str(K[1, 2] - h / 2)])
        doc["intrinsics"].append(it)
        R, t = E[:3, :3], E[:3, 3]
        doc["views"].append({"viewId": str(i), "poseId": str(i), "intrinsicId": str(100 + i), "path": name,
                             "width": str(w), "height": str(h)})
        doc["poses"].append({"poseId": str(i), "pose": {"transform": {
            "rotation": [str(x) for x in R.flatten(order="F")], "center": [str(x) for x in -R.T @ t]},
            "locked": "0"}})
    for j, X in enumerate(_surface_points(views, 40)):
        doc["structure"].append({"landmarkId": str(j), "X": [str(x) for x in X]})
    return doc


@pytest.mark.parametrize("version", [(1, 0, 0), (1, 2, 5)], ids=["v1.0", "v1.2.5"])
def test_meshroom_cameras_sfm(tmp_path, scene, version):
    names = [f"{n}.png" for n in scene.names]
    terms = (-0.1, 0.03, 0.0)
    (tmp_path / "cameras.sfm").write_text(json.dumps(_sfm(scene, names, version=version, terms=terms)))
    _write_photos(tmp_path, scene, names, terms=np.array([terms[0], terms[1], 0.0, 0.0, terms[2]]))
    model = read_camera_model(tmp_path)
    pts = _box_points(scene)
    for i, shot in enumerate(model.shots):
        np.testing.assert_allclose(shot.K, scene.K[i], atol=1e-6)
        np.testing.assert_allclose(shot.world_to_cam, scene.world_to_cam[i], atol=1e-9)
        expected, _ = cv2.projectPoints(pts, cv2.Rodrigues(scene.world_to_cam[i][:3, :3])[0],
                                        scene.world_to_cam[i][:3, 3], _cv_camera(scene.K[i]),
                                        np.array([terms[0], terms[1], 0, 0, terms[2]]))
        np.testing.assert_allclose(_ours(shot, pts), expected.reshape(-1, 2) + 0.5, atol=1e-6)
    views = vr.load_views(tmp_path, device=HOST)
    _masks_agree(views, scene, tolerance=0.02)
    assert _hull_silhouettes(views) > 0.9


# ---------------------------------------------------------------- Metashape (cameras.xml)


def _agisoft_project(X_world, chunk_R, chunk_T, chunk_s, cam_to_chunk, sensor, w, h):
    """The manual's camera model, as written there: world -> chunk -> camera, then
    x' = x(1 + K1 r^2 + K2 r^4) + P1 (r^2 + 2 x^2) + 2 P2 x y, y' = ... + P2 (r^2 + 2 y^2) + 2 P1 x y,
    u = w/2 + cx + x' f + x' B1 + y' B2, v = h/2 + cy + y' f."""
    chunk = (X_world - chunk_T) @ chunk_R / chunk_s
    cam = (chunk - cam_to_chunk[:3, 3]) @ cam_to_chunk[:3, :3]
    x, y = cam[:, 0] / cam[:, 2], cam[:, 1] / cam[:, 2]
    r2 = x * x + y * y
    k1, k2, p1, p2, b1, b2 = (sensor[k] for k in ("k1", "k2", "p1", "p2", "b1", "b2"))
    xd = x * (1 + k1 * r2 + k2 * r2 * r2) + p1 * (r2 + 2 * x * x) + 2 * p2 * x * y
    yd = y * (1 + k1 * r2 + k2 * r2 * r2) + p2 * (r2 + 2 * y * y) + 2 * p1 * x * y
    f = sensor["f"]
    return np.stack([w / 2 + sensor["cx"] + xd * f + xd * b1 + yd * b2, h / 2 + sensor["cy"] + yd * f], 1)


def test_metashape_cameras_xml(tmp_path, scene):
    names = [f"{n}.png" for n in scene.names]
    w, h = scene.image_sizes[0]
    K = scene.K[0]
    sensor = {"f": K[0, 0], "cx": K[0, 2] - w / 2, "cy": K[1, 2] - h / 2, "k1": -0.08, "k2": 0.02, "p1": 0.001,
              "p2": -0.0015, "b1": 0.0, "b2": 0.0}
    assert np.allclose(scene.K, K)  # one sensor for all
    angle = 0.4
    chunk_R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    chunk_T, chunk_s = np.array([0.3, -0.2, 0.1]), 2.5
    doc = ET.Element("document", version="1.5.0")
    chunk = ET.SubElement(doc, "chunk", label="Chunk 1", enabled="true")
    sensors = ET.SubElement(chunk, "sensors")
    s = ET.SubElement(sensors, "sensor", id="0", label="cam", type="frame")
    ET.SubElement(s, "resolution", width=str(w), height=str(h))
    calib = ET.SubElement(s, "calibration", type="frame", **{"class": "adjusted"})
    ET.SubElement(calib, "resolution", width=str(w), height=str(h))
    for key in ("f", "cx", "cy", "k1", "k2", "p1", "p2"):
        ET.SubElement(calib, key).text = repr(float(sensor[key]))
    cams = ET.SubElement(chunk, "cameras")
    transforms = []
    for i, name in enumerate(names):
        c2w = np.linalg.inv(scene.world_to_cam[i])
        cam_to_chunk = np.eye(4)
        cam_to_chunk[:3, :3] = chunk_R.T @ c2w[:3, :3]
        cam_to_chunk[:3, 3] = chunk_R.T @ (c2w[:3, 3] - chunk_T) / chunk_s
        transforms.append(cam_to_chunk)
        c = ET.SubElement(cams, "camera", id=str(i), sensor_id="0", label=name.rsplit(".", 1)[0])
        ET.SubElement(c, "transform").text = " ".join(repr(float(x)) for x in cam_to_chunk.ravel())
    ET.SubElement(cams, "camera", id="99", sensor_id="0", label="not aligned")
    t = ET.SubElement(chunk, "transform")
    ET.SubElement(t, "rotation").text = " ".join(repr(float(x)) for x in chunk_R.ravel())
    ET.SubElement(t, "translation").text = " ".join(repr(float(x)) for x in chunk_T)
    ET.SubElement(t, "scale").text = repr(chunk_s)
    region = ET.SubElement(chunk, "region")
    corners = scene.box_corners()
    centre_chunk = chunk_R.T @ (corners.mean(0) - chunk_T) / chunk_s
    ET.SubElement(region, "center").text = " ".join(repr(float(x)) for x in centre_chunk)
    ET.SubElement(region, "size").text = " ".join(repr(float(x)) for x in (corners.max(0) - corners.min(0)) * 1.4 / chunk_s)
    ET.SubElement(region, "R").text = " ".join(repr(float(x)) for x in chunk_R.T.ravel())
    ET.ElementTree(doc).write(tmp_path / "cameras.xml")
    terms = np.array([sensor["k1"], sensor["k2"], sensor["p2"], sensor["p1"]])  # Agisoft's P1 is OpenCV's p2
    _write_photos(tmp_path / "images", scene, names, terms=terms)
    model = read_camera_model(tmp_path / "cameras.xml")
    assert len(model.shots) == len(scene) and "not aligned" in model.notes[0]
    pts = _box_points(scene)
    worst = 0.0
    for i, shot in enumerate(model.shots):
        expected = _agisoft_project(pts, chunk_R, chunk_T, chunk_s, transforms[i], sensor, w, h)
        worst = max(worst, float(np.abs(_ours(shot, pts) - expected).max()))
    print(f"Metashape cameras.xml: reprojection against the manual's camera model, worst {worst:.1e} px")
    assert worst < 1e-6
    views = vr.load_views(tmp_path, device=HOST)
    _masks_agree(views, scene, tolerance=0.02)
    centre = views.box_corners().mean(0)
    np.testing.assert_allclose(centre, corners.mean(0), atol=1e-9)  # the region, mapped back to the world
    assert _hull_silhouettes(views) > 0.9


# ---------------------------------------------------------------- Bundler (bundle.out + list.txt)


def test_bundler_out(tmp_path, scene):
    """A bundle.out as Bundler's manual defines it: X_cam = R X + t looking down -z, p = -X_cam /
    z_cam, r(p) = 1 + k1 |p|^2 + k2 |p|^4, the image point f r(p) p from the image centre, y up."""
    names = [f"{n}.jpg" for n in scene.names]
    k1, k2 = -0.09, 0.02
    flip = np.diag([1.0, -1.0, -1.0])
    lines = ["# Bundle file v0.3", f"{len(scene) + 1} 20"]
    for i in range(len(scene)):
        R, t = flip @ scene.world_to_cam[i][:3, :3], flip @ scene.world_to_cam[i][:3, 3]
        lines += [f"{scene.K[i][0, 0]!r} {k1!r} {k2!r}"] + [" ".join(repr(float(x)) for x in row) for row in R]
        lines.append(" ".join(repr(float(x)) for x in t))
    lines += ["0 0 0"] + ["1 0 0", "0 1 0", "0 0 1", "0 0 0"]  # a camera Bundler did not reconstruct
    for X in _surface_points(scene, 20):
        lines += [" ".join(repr(float(x)) for x in X), "128 128 128", "0"]
    (tmp_path / "bundle.out").write_text("\n".join(lines) + "\n")
    (tmp_path / "list.txt").write_text("\n".join(f"photos/{n} 0 {scene.K[0][0, 0]}" for n in names) +
                                       "\nphotos/lost.jpg\n")
    w, h = scene.image_sizes[0]
    assert np.allclose(scene.K[:, :2, 2], [w / 2, h / 2])  # Bundler's principal point is the centre
    _write_photos(tmp_path / "photos", scene, names, terms=np.array([k1, k2, 0.0, 0.0]), masks_as="masks")
    model = read_camera_model(tmp_path)
    assert len(model.shots) == len(scene) and "not reconstructed" in model.notes[0]
    test_pts = _box_points(scene)
    worst = 0.0
    for i, shot in enumerate(model.shots):
        R, t = flip @ scene.world_to_cam[i][:3, :3], flip @ scene.world_to_cam[i][:3, 3]
        P = test_pts @ R.T + t
        p = -P[:, :2] / P[:, 2:3]
        n2 = (p ** 2).sum(1, keepdims=True)
        xy = scene.K[i][0, 0] * (1 + k1 * n2 + k2 * n2 ** 2) * p
        expected = np.stack([w / 2 + xy[:, 0], h / 2 - xy[:, 1]], 1)
        worst = max(worst, float(np.abs(_ours(shot, test_pts) - expected).max()))
    print(f"Bundler bundle.out: reprojection against the manual's projection, worst {worst:.1e} px")
    assert worst < 1e-6
    views = vr.load_views(tmp_path, device=HOST)
    _masks_agree(views, scene, tolerance=0.02)
    assert _hull_silhouettes(views) > 0.9


# ---------------------------------------------------------------- the box


@pytest.mark.parametrize("scene_name", ["torus", "eyes"])
def test_a_box_reaching_close_to_a_camera_gives_the_tight_boxs_hull(scene_name):
    """A box stretched 97% of the way to a camera, at the same voxel size: the levels of detail
    come from where the object can be, so the hull is the tight box's."""
    views = vr.load_views(f"sample:{scene_name}", views=16, size=(200, 150), device=HOST)
    from bench.box_stretch import stretched

    tight, big, resolution = stretched(views, 64, camera=0)
    a = vr.reconstruct(tight, resolution=64, device=HOST, colors=False)
    b = vr.reconstruct(big, resolution=resolution, device=HOST, colors=False)
    assert b.report["voxel_size"] == pytest.approx(a.report["voxel_size"], rel=1e-12)
    assert abs(b.report["metrics"]["iou"] - a.report["metrics"]["iou"]) <= 0.005
    assert b.report["metrics"]["silhouette_iou_min"] > 0.95
