"""Volumetric video: a sequence's frames on a Dask cluster give the meshes frame-by-frame runs give,
a second run goes on from what the first wrote, and a failing frame does not stop the others."""

import json
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

import volrecon as vr
from volrecon import mesh
from volrecon.errors import InputError
from volrecon.formats.views_folder import load_views_folder
from volrecon.grid import make_grid
from volrecon.sequence import frame_complete, sample_pose, write_sample_sequence
from volrecon.synthetic import make_scene

from ..conftest import HOST

RESOLUTION = 28


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sequence") / "in"
    poses = write_sample_sequence(folder, frames=4, views=8, size=(80, 60), device=HOST)
    return folder, poses


@pytest.fixture(scope="module")
def cluster():
    import distributed

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        with distributed.Client(c) as client:
            yield client


def _frame_by_frame(folder, frame_id, tmp_path):
    res = vr.reconstruct(load_views_folder(folder / frame_id), resolution=RESOLUTION, device=HOST)
    path = tmp_path / f"direct-{frame_id}.ply"
    mesh.write_ply(path, res.vertices, res.faces, res.colors)
    return path.read_bytes()


def test_the_cluster_gives_the_frame_by_frame_meshes_bit_for_bit(sample, cluster, tmp_path):
    folder, _ = sample
    out = tmp_path / "out"
    seen = []
    doc = vr.reconstruct_sequence(folder, out=out, client=cluster, resolution=RESOLUTION, device=HOST,
                                  progress=seen.append)
    assert doc["engine"] == "dask" and doc["scheduler"] == cluster.scheduler.address and doc["workers"] == 2
    assert [f["frame"] for f in doc["frames"]] == ["0000", "0001", "0002", "0003"]
    assert all(f["status"] == "done" for f in doc["frames"]) and len(seen) == 4
    assert json.loads((out / "sequence.json").read_text()) == doc
    for f in doc["frames"]:
        assert (out / f["mesh"]).read_bytes() == _frame_by_frame(folder, f["frame"], tmp_path)
        report = json.loads((out / f["report"]).read_text())
        assert report["sequence"]["frame"] == f["frame"]
        assert report["sequence"]["mesh_bytes"] == (out / f["mesh"]).stat().st_size


def test_a_second_run_redoes_only_the_missing_and_the_incomplete(sample, cluster, tmp_path):
    folder, _ = sample
    out = tmp_path / "out"
    vr.reconstruct_sequence(folder, out=out, client=cluster, resolution=RESOLUTION, device=HOST)
    whole = (out / "0001.ply").read_bytes()
    (out / "0001.ply").write_bytes(whole[: len(whole) // 2])  # a worker killed while writing
    (out / "0002.json").unlink()  # killed before its report
    assert not frame_complete(out, "0001") and not frame_complete(out, "0002") and frame_complete(out, "0000")
    doc = vr.reconstruct_sequence(folder, out=out, client=cluster, resolution=RESOLUTION, device=HOST)
    assert [f["status"] for f in doc["frames"]] == ["skipped", "done", "done", "skipped"]
    assert (out / "0001.ply").read_bytes() == whole
    assert all(frame_complete(out, f"{i:04d}") for i in range(4))
    assert not list(out.glob("*.part"))


def test_a_failing_frame_is_recorded_and_the_others_go_on(sample, cluster, tmp_path):
    folder, _ = sample
    broken = tmp_path / "in"
    shutil.copytree(folder, broken)
    lost = sorted((broken / "0002" / "masks").iterdir())[3]
    lost.unlink()
    doc = vr.reconstruct_sequence(broken, out=tmp_path / "out", client=cluster, resolution=RESOLUTION, device=HOST)
    status = {f["frame"]: f for f in doc["frames"]}
    assert status["0002"]["status"] == "failed" and lost.name in status["0002"]["error"]
    assert [status[i]["status"] for i in ("0000", "0001", "0003")] == ["done"] * 3
    assert not (tmp_path / "out" / "0002.ply").exists()


def test_frames_beside_one_camera_model(sample, cluster, tmp_path):
    """One views.json for the rig, frames/<id>/ with each frame's photos and masks."""
    folder, _ = sample
    rig = tmp_path / "rig"
    (rig / "frames").mkdir(parents=True)
    shutil.copy(folder / "0000" / "views.json", rig / "views.json")
    for frame_id in ("0000", "0003"):
        shutil.copytree(folder / frame_id / "masks", rig / "frames" / f"take{frame_id}" / "masks")
        shutil.copytree(folder / frame_id / "images", rig / "frames" / f"take{frame_id}" / "images")
    assert [f.id for f in vr.sequence_frames(rig)] == ["take0000", "take0003"]
    out = tmp_path / "out"
    doc = vr.reconstruct_sequence(rig, out=out, client=cluster, resolution=RESOLUTION, device=HOST)
    assert all(f["status"] == "done" for f in doc["frames"])
    views = load_views_folder(rig / "frames" / "take0003", model=rig / "views.json")
    np.testing.assert_array_equal(views.masks[0], load_views_folder(folder / "0003").masks[0])
    res = vr.reconstruct(views, resolution=RESOLUTION, device=HOST)
    got, _ = mesh.read_ply(out / "take0003.ply")
    np.testing.assert_array_equal(got, res.vertices)


def test_frames_in_another_camera_format(sample, cluster, tmp_path):
    """Frames that are COLMAP models (no box stated: one found per frame), and one COLMAP model for
    the rig with frames/<id>/ holding the photos and masks under the model's names: the meshes
    of frame-by-frame runs on what vr.load_views and load_frame_views read."""
    from volrecon.formats import load_frame_views, save_colmap

    folder, _ = sample
    each, rig = tmp_path / "each", tmp_path / "rig"
    for frame_id in ("0001", "0002"):
        save_colmap(load_views_folder(folder / frame_id), each / frame_id)
    save_colmap(load_views_folder(folder / "0000"), rig)  # the rig's cameras (they are every frame's)
    for frame_id in ("0001", "0002"):
        for sub in ("images", "masks"):
            shutil.copytree(each / frame_id / sub, rig / "frames" / f"t{frame_id}" / sub)
    (rig / "frames" / "t0002" / "masks" / "notes").mkdir()  # not a frame's file: the names come from the model
    shutil.rmtree(rig / "images")  # the model's own photos are not the frames'
    for name, seq, read in (("each", each, lambda f: vr.load_views(each / f, device=HOST)),
                            ("rig", rig, lambda f: load_frame_views(rig, rig / "frames" / f"t{f}", device=HOST))):
        doc = vr.reconstruct_sequence(seq, out=tmp_path / f"out-{name}", client=cluster, resolution=RESOLUTION,
                                      device=HOST)
        assert [f["status"] for f in doc["frames"]] == ["done", "done"], doc["frames"]
        for f, frame_id in zip(doc["frames"], ("0001", "0002")):
            res = vr.reconstruct(read(frame_id), resolution=RESOLUTION, device=HOST)
            path = tmp_path / f"direct-{name}-{frame_id}.ply"
            mesh.write_ply(path, res.vertices, res.faces, res.colors)
            assert (tmp_path / f"out-{name}" / f["mesh"]).read_bytes() == path.read_bytes()
    views = load_frame_views(rig, rig / "frames" / "t0002", device=HOST)
    np.testing.assert_array_equal(views.masks[2], load_views_folder(folder / "0002").masks[2])
    (rig / "frames" / "t0001" / "images" / sorted((rig / "frames" / "t0001" / "images").iterdir())[0].name).unlink()
    with pytest.raises(InputError, match="COLMAP image .* is not in .*t0001"):
        load_frame_views(rig, rig / "frames" / "t0001", device=HOST)


def test_one_box_follows_the_object_or_holds_every_frame(sample, cluster, tmp_path):
    folder, poses = sample
    auto = vr.reconstruct_sequence(folder, out=tmp_path / "auto", client=cluster, resolution=RESOLUTION,
                                   device=HOST, box="auto")
    union = vr.reconstruct_sequence(folder, out=tmp_path / "union", client=cluster, resolution=RESOLUTION,
                                    device=HOST, box="union")
    boxes = {name: [np.asarray(json.loads((tmp_path / name / f["report"]).read_text())["sequence"]["box_to_world"])
                    for f in doc["frames"]] for name, doc in (("auto", auto), ("union", union))}
    assert all(np.array_equal(b, boxes["union"][0]) for b in boxes["union"])  # one box
    assert not all(np.allclose(b, boxes["auto"][0]) for b in boxes["auto"])  # the box moves with the object
    lo, hi = (np.asarray(c) for c in union["box_to_world"])
    for pose in poses:  # every frame's object inside the one box
        v, _ = make_scene("sphere", views=1, size=(8, 6), device=HOST, pose=pose).ground_truth.mesh(48)
        assert np.all(v >= lo - 1e-6) and np.all(v <= hi + 1e-6)


def test_sequence_errors_name_the_folder(tmp_path):
    with pytest.raises(InputError, match="holds no frames"):
        vr.sequence_frames(tmp_path)
    (tmp_path / "frames").mkdir()
    with pytest.raises(InputError, match="no camera model beside it"):
        vr.sequence_frames(tmp_path)
    with pytest.raises(InputError, match="box must be one of"):
        vr.reconstruct_sequence(tmp_path, out=tmp_path / "out", box="moving")


def test_the_sample_sequence_moves_and_deforms_with_its_truth(sample):
    """Each frame's masks are the posed shape's: the true occupancy projects inside every mask,
    and the frames' volumes stay the shape's (the stretch keeps the volume)."""
    folder, poses = sample
    assert not np.allclose(poses[0], poses[1])
    volumes = []
    for i, pose in enumerate(poses):
        views = load_views_folder(folder / f"{i:04d}")
        truth = make_scene("sphere", views=1, size=(8, 6), device=HOST, pose=pose).ground_truth
        grid = make_grid(views.box_to_world, 40)
        inside = truth.occupancy(grid)
        volumes.append(inside.sum() * grid.voxel_size ** 3)
        points = grid.voxel_centers()[inside]
        for v in range(len(views)):
            P = views.K[v] @ views.world_to_cam[v][:3]
            q = np.c_[points, np.ones(len(points))] @ P.T
            px = np.clip((q[:, :2] / q[:, 2:]).astype(int), 0, [views.masks[v].shape[1] - 1, views.masks[v].shape[0] - 1])
            assert (views.masks[v][px[:, 1], px[:, 0]] > 0).mean() > 0.995
    assert np.ptp(volumes) < 0.08 * np.mean(volumes)
    assert sample_pose(0, 24)[0, 0] == pytest.approx(1.0)


def test_the_command_line_runs_on_a_scheduler_and_workers_started_by_dask(sample, tmp_path):
    """`dask scheduler` and two `dask worker` processes, as a user would start them; the frames'
    meshes are those of the local cluster."""
    folder, _ = sample
    scheduler_file = tmp_path / "scheduler.json"
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    procs = [subprocess.Popen(dask + ["--scheduler-file", str(scheduler_file), "--host", "127.0.0.1",
                                      "--port", "0", "--dashboard-address", ":0"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        for _ in range(300):
            if scheduler_file.exists() and scheduler_file.stat().st_size:
                break
            time.sleep(0.1)
        address = json.loads(scheduler_file.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address,
                                           "--nthreads", "1", "--nworkers", "1", "--no-dashboard"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(address) as client:
            client.wait_for_workers(2, timeout=120)
        from volrecon.__main__ import main

        out = tmp_path / "out"
        assert main(["sequence", str(folder), "--out", str(out), "--scheduler", address,
                     "--resolution", str(RESOLUTION), "--device", HOST, "--quiet"]) == 0
        doc = json.loads((out / "sequence.json").read_text())
        assert doc["scheduler"] == address and doc["workers"] == 2
        for f in doc["frames"]:
            assert f["status"] == "done"
            assert (out / f["mesh"]).read_bytes() == _frame_by_frame(folder, f["frame"], tmp_path)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def test_ctrl_c_stops_the_run_and_leaves_only_complete_frames(tmp_path):
    import os
    import signal

    # Sixteen frames on one worker: seconds of work left when the first one is written.
    folder = tmp_path / "in"
    write_sample_sequence(folder, frames=16, views=8, size=(80, 60), device=HOST)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "volrecon", "sequence", str(folder), "--out", str(out),
                             "--workers", "1", "--resolution", "160", "--device", HOST],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy(),
                            # A job started in the background (as CI may be) ignores SIGINT, and so
                            # would the child: give it a terminal's default, where Ctrl-C interrupts.
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        end = time.time() + 240
        while not list(out.glob("*.json")) and proc.poll() is None and time.time() < end:
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read()[-2000:]
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-2000:]
    assert "a second run goes on from them" in err
    reports = [p for p in out.glob("*.json") if p.name != "sequence.json"]
    assert reports and all(frame_complete(out, p.stem) for p in reports)
    assert len(reports) < 16  # stopped before the end
    doc = vr.reconstruct_sequence(folder, out=out, workers=1, resolution=160, device=HOST)
    assert {f["status"] for f in doc["frames"]} <= {"done", "skipped"}
    assert sum(f["status"] == "skipped" for f in doc["frames"]) >= len(reports)


def test_a_cancel_ends_the_run_and_keeps_the_finished_frames(sample, cluster, tmp_path):
    folder, _ = sample
    out = tmp_path / "out"
    ended = []
    with pytest.raises(vr.Cancelled, match="frames written so far are complete"):
        vr.reconstruct_sequence(folder, out=out, client=cluster, resolution=RESOLUTION, device=HOST,
                                progress=ended.append, cancel=lambda: len(ended) >= 1)
    assert ended and all(frame_complete(out, e["frame"]) for e in ended)
    assert not (out / "sequence.json").exists()
    doc = vr.reconstruct_sequence(folder, out=out, client=cluster, resolution=RESOLUTION, device=HOST)
    assert sum(f["status"] == "skipped" for f in doc["frames"]) >= len(ended)
    assert all(frame_complete(out, f"{i:04d}") for i in range(4))
