"""Volumetric video: every frame of a multi-camera capture reconstructed on a Dask cluster.

A sequence is a folder of frames: either its subfolders in sorted order, each one a views folder
:func:`volrecon.load_views` reads (any camera format; :func:`volrecon.save_views` writes one), or,
beside one camera model of any format, the folders ``frames/<frame id>/`` holding each frame's
photos and masks under the names the model gives.

Each frame is one task on the cluster (a GPU worker, one thread, takes one frame at a time). A
frame's mesh and report are written under temporary names and renamed, the report last, so a
frame whose report is there and names its mesh's size is complete; a second run skips those and
redoes the rest. A task that fails is retried once, then recorded as failed with its error while
the other frames go on.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError

BOXES = ("views", "auto", "union")
ENGINE = "dask"


@dataclass(frozen=True)
class Frame:
    """One frame of a sequence: its id (the folder's name) and how its views are read."""

    id: str
    folder: Path  # where its photos and masks are
    model: Path | None = None  # the folder of the shared camera model (None: the frame's own)

    def views(self, *, device: str = "auto"):
        """The frame's views (``device``: where a box is searched for, when the cameras state none)."""
        from . import formats

        if self.model is None:
            return formats.load_views(self.folder, device=device)
        return formats.load_frame_views(self.model, self.folder, device=device)


def sequence_frames(path) -> list[Frame]:
    """The frames of the sequence at ``path``, in order (see the module's text for the layouts)."""
    root = Path(path)
    if not root.is_dir():
        raise InputError(f"sequence {root} is not a folder")
    from .formats import holds_camera_model

    if (root / "frames").is_dir():
        if not holds_camera_model(root):
            raise InputError(f"sequence {root} has frames/ but no camera model beside it to name the cameras "
                             f"(views.json, transforms.json, a COLMAP sparse/ model, ...)")
        frames = [Frame(d.name, d, root) for d in sorted(d for d in (root / "frames").iterdir() if d.is_dir())]
    else:
        frames = [Frame(d.name, d) for d in sorted(d for d in root.iterdir() if holds_camera_model(d))]
    if not frames:
        raise InputError(f"sequence {root} holds no frames: subfolders each with a camera model (views.json, "
                         f"transforms.json, a COLMAP model, ...), or frames/<id>/ folders beside one camera model")
    return frames


def frame_outputs(out: Path, frame_id: str) -> tuple[Path, Path]:
    """(mesh, report) paths of one frame under ``out``."""
    return out / f"{frame_id}.ply", out / f"{frame_id}.json"


def frame_complete(out: Path, frame_id: str) -> bool:
    """Whether the frame's report is there, reads, and names the size of the mesh beside it."""
    mesh_path, report_path = frame_outputs(out, frame_id)
    try:
        report = json.loads(report_path.read_text())
        return mesh_path.stat().st_size == int(report["sequence"]["mesh_bytes"])
    except (OSError, ValueError, KeyError, TypeError):
        return False


def run_frame(frame: Frame, out: str, method: str, resolution: int, device: str, options: dict,
              box) -> dict:
    """One frame's task: reconstruct, write the mesh then the report (each renamed into place),
    and return the report's summary. ``box``: None (the views' own), "auto", or a (lo, hi) pair."""
    import volrecon as vr
    from . import mesh
    from .hull import auto_box

    started = time.perf_counter()
    views = frame.views(device=device)
    if box == "auto":
        views = views.with_box(auto_box(views, device=device))
    elif box is not None:
        views = views.with_box(box)
    res = vr.reconstruct(views, method=method, resolution=resolution, device=device, **options)
    out_dir = Path(out)
    mesh_path, report_path = frame_outputs(out_dir, frame.id)
    part = mesh_path.with_name(mesh_path.name + ".part")
    mesh.write_ply(part, res.vertices, res.faces, res.colors)
    os.replace(part, mesh_path)
    report = dict(res.report)
    report["sequence"] = {"frame": frame.id, "mesh": mesh_path.name, "mesh_bytes": mesh_path.stat().st_size,
                          "box_to_world": views.box_to_world.tolist()}
    part = report_path.with_name(report_path.name + ".part")
    part.write_text(json.dumps(report, indent=1))
    os.replace(part, report_path)
    return {"frame": frame.id, "status": "done", "mesh": mesh_path.name, "report": report_path.name,
            "faces": int(len(res.faces)), "seconds": round(time.perf_counter() - started, 3),
            "silhouette_iou_mean": report.get("metrics", {}).get("silhouette_iou_mean")}


def union_box(frames: list[Frame], device: str):
    """One box for every frame: the union of each frame's automatic box."""
    from .hull import auto_box
    from .viewset import box_to_world_matrix

    corners = []
    for frame in frames:
        m = box_to_world_matrix(auto_box(frame.views(device=device), device=device))
        unit = np.array([[x, y, z, 1.0] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        corners.append((unit @ m.T)[:, :3])
    corners = np.concatenate(corners)
    return tuple(corners.min(axis=0).tolist()), tuple(corners.max(axis=0).tolist())


def reconstruct_sequence(path, *, out, client=None, workers: int = 2, method: str = "visual_hull",
                         resolution: int = 128, device: str = "auto", box: str = "views",
                         options: dict | None = None, retries: int = 1, progress=None, cancel=None) -> dict:
    """Reconstruct every frame of a sequence on a Dask cluster.

    Parameters
    ----------
    path : str or Path
        The sequence (:func:`sequence_frames`).
    out : str or Path
        Where ``<frame>.ply``, ``<frame>.json`` and ``sequence.json`` go.
    client : distributed.Client, optional
        The cluster to run on; without one, a local cluster of ``workers`` processes of one
        thread each is started and closed.
    method, resolution, device, options
        As :func:`volrecon.reconstruct` takes them, for every frame.
    box : {"views", "auto", "union"}
        Each frame's own box (as its views.json gives it), an automatic box per frame that follows
        the object, or one box for all: the union of the automatic ones.
    retries : int
        Times a failing frame is tried again before it is recorded as failed.
    progress : callable, optional
        ``progress(entry)`` for each frame as it ends (done, skipped or failed).
    cancel : callable, optional
        Asked a few times a second while frames run; when it returns True the frames not yet
        finished are cancelled and :class:`volrecon.Cancelled` is raised (the frames written so
        far stay, complete, for a later run to skip).

    Returns
    -------
    dict
        What ``sequence.json`` holds: the engine, the scheduler's address, the settings and an
        entry per frame in order.
    """
    if box not in BOXES:
        raise InputError(f"box must be one of {', '.join(BOXES)}, got {box!r}")
    from .methods import get_method

    method = get_method(method).name
    frames = sequence_frames(path)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    own_client = client is None
    if own_client:
        try:
            from distributed import Client, LocalCluster
        except ImportError as exc:  # the wheel's optional extra
            raise InputError("a sequence runs on Dask: pip install 'volrecon[sequence]' (dask and distributed)") from exc

        if int(workers) < 1:
            raise InputError(f"workers must be at least 1, got {workers}")
        cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                               dashboard_address=":0")  # any free port: two runs at once do not clash
        client = Client(cluster)
    try:
        return _run(client, frames, out_dir, method=method, resolution=int(resolution), device=device, box=box,
                    options=dict(options or {}), retries=int(retries), progress=progress, cancel=cancel)
    finally:
        if own_client:
            client.close()
            cluster.close()


def _run(client, frames, out_dir: Path, *, method, resolution, device, box, options, retries, progress,
         cancel) -> dict:
    from distributed import wait

    from .errors import Cancelled

    entries = {}
    todo = []
    for frame in frames:
        if frame_complete(out_dir, frame.id):
            mesh_path, report_path = frame_outputs(out_dir, frame.id)
            entries[frame.id] = {"frame": frame.id, "status": "skipped", "mesh": mesh_path.name,
                                 "report": report_path.name}
            if progress is not None:
                progress(entries[frame.id])
        else:
            todo.append(frame)
    frame_box = "auto" if box == "auto" else None
    if box == "union":
        frame_box = client.submit(union_box, frames, device, pure=False).result()
    futures = {client.submit(run_frame, frame, str(out_dir), method, resolution, device, options, frame_box,
                             key=f"volrecon-frame-{frame.id}-{time.time_ns()}", retries=retries, pure=False): frame
               for frame in todo}
    pending = set(futures)
    try:
        while pending:
            if cancel is not None and cancel():
                raise Cancelled("sequence cancelled; the frames written so far are complete")
            try:
                finished, pending = wait(pending, timeout=0.2, return_when="FIRST_COMPLETED")
            except TimeoutError:
                continue
            for future in sorted(finished, key=lambda f: futures[f].id):
                frame = futures[future]
                try:
                    entry = future.result()
                except Exception as exc:  # recorded, the other frames go on
                    entry = {"frame": frame.id, "status": "failed", "error": f"{type(exc).__name__}: {exc}"}
                entries[frame.id] = entry
                if progress is not None:
                    progress(entry)
    except BaseException:
        client.cancel(list(futures))  # Ctrl-C: what is written stays, complete or not there at all
        raise
    doc = {"engine": ENGINE, "scheduler": client.scheduler.address, "workers": len(client.scheduler_info()["workers"]),
           "method": method, "resolution": resolution, "device": device, "box": box,
           "frames": [entries[f.id] for f in frames]}
    if box == "union":
        doc["box_to_world"] = frame_box
    part = out_dir / "sequence.json.part"
    part.write_text(json.dumps(doc, indent=1))
    os.replace(part, out_dir / "sequence.json")
    return doc


def write_sample_sequence(directory, *, scene: str = "sphere", frames: int = 24, views: int = 16,
                          size: tuple[int, int] = (320, 240), device: str = "auto") -> list[np.ndarray]:
    """Author the sample sequence: ``scene`` moving on a loop, turning and breathing (stretched
    along one axis, squeezed along the others) over ``frames`` frames before ``views`` fixed
    cameras, a views folder per frame. Returns each frame's pose (object to world); each frame's
    truth is the scene under it (``make_scene(..., pose=)``)."""
    from .formats.views_folder import save_views
    from .synthetic import make_scene

    d = Path(directory)
    poses = [sample_pose(i, frames) for i in range(frames)]
    for i, pose in enumerate(poses):
        save_views(make_scene(scene, views=views, size=size, device=device, pose=pose), d / f"{i:04d}")
    (d / "truth.json").write_text(json.dumps({"scene": scene, "poses": [p.tolist() for p in poses]}, indent=1))
    return poses


def sample_pose(i: int, frames: int) -> np.ndarray:
    """Frame ``i``'s pose in the sample sequence: a loop of 0.2 in x-y, a bob of 0.08 in z, a turn
    of a quarter about z, a stretch of up to 25 % along x with the volume kept."""
    t = 2 * np.pi * i / max(frames, 1)
    stretch = 1.0 + 0.25 * np.sin(t) ** 2
    scale = np.diag([stretch, 1 / np.sqrt(stretch), 1 / np.sqrt(stretch)])
    a = 0.5 * np.pi * i / max(frames, 1)
    turn = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    pose = np.eye(4)
    pose[:3, :3] = turn @ scale
    pose[:3, 3] = (0.2 * np.cos(t) - 0.2, 0.2 * np.sin(t), 0.08 * np.sin(2 * t))
    return pose
