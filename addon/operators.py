"""The one Reconstruct operator: modal with progress and Esc in the UI, synchronous headless."""

from __future__ import annotations

import json
from pathlib import Path

import bpy

import volrecon as vr

from . import scene_io, sequence
from .job import CANCELLED, FINISHED, SolveJob


def _summary(report: dict) -> str:
    m = report.get("metrics", {})
    return (f"{report['mesh']['faces']} faces, silhouette IoU min {m.get('silhouette_iou_min', 0):.3f}, "
            f"{report['seconds']['total']:.2f} s on {report['device']}")


# The run going on in this Blender, for the panel to show (None when none is).
_RUNNING: dict | None = None


def running_state() -> dict | None:
    """{"stage", "progress"} of the Reconstruct run in progress, or None."""
    return _RUNNING


def _show_running(context, state: dict | None) -> None:
    global _RUNNING
    _RUNNING = state
    for area in getattr(context.screen, "areas", ()):
        if area.type == "VIEW_3D":
            area.tag_redraw()


class VOLRECON_OT_reconstruct(bpy.types.Operator):
    """Reconstruct a mesh from the scene's cameras and their views"""

    bl_idname = "volrecon.reconstruct"
    bl_label = "Reconstruct"
    bl_options = {"REGISTER", "UNDO"}

    _timer = None
    _job = None

    def execute(self, context):
        options = scene_io.Options.from_settings(context.scene.volrecon)
        try:
            _, report = scene_io.reconstruct_scene(context.scene, options)
        except vr.InputError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        _report_warnings(self, report)
        self.report({"INFO"}, _summary(report))
        return {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        self._job = SolveJob(context.scene, scene_io.Options.from_settings(context.scene.volrecon))
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.progress_begin(0, 100)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _finish(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)
        _show_running(context, None)

    def modal(self, context, event):
        job = self._job
        if event.type == "ESC":
            job.cancel()
        elif event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            state = job.poll()
        except vr.InputError as exc:
            self._finish(context)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except BaseException:
            self._finish(context)  # a bug: take the timer and progress bar down, then let it raise
            raise
        if state == CANCELLED:
            self._finish(context)
            self.report({"WARNING"}, "Reconstruction cancelled; the scene is unchanged")
            return {"CANCELLED"}
        if state == FINISHED:
            self._finish(context)
            _report_warnings(self, job.result.report)
            self.report({"INFO"}, _summary(job.result.report))
            return {"FINISHED"}
        context.window_manager.progress_update(int(100 * job.progress))
        context.workspace.status_text_set(f"volrecon: {job.stage} {100 * job.progress:.0f}%  (Esc to cancel)")
        _show_running(context, {"stage": job.stage, "progress": float(job.progress)})
        return {"RUNNING_MODAL"}


def _report_warnings(operator, report: dict) -> None:
    for warning in report.get("warnings", ()):
        operator.report({"WARNING"}, warning)


class _ImportCameras:
    """Cameras of a calibration folder or camera file, each with its photo as background image."""

    bl_options = {"REGISTER", "UNDO"}

    def path(self) -> Path:
        return Path(bpy.path.abspath(self.filepath))

    def execute(self, context):
        path = self.path()
        try:
            # A file browser's folder pick may end in a file name that is not there: take its folder.
            cams = scene_io.import_camera_model(context.scene, path if path.exists() else path.parent)
        except vr.InputError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Imported {len(cams)} cameras")
        return {"FINISHED"}

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}


class VOLRECON_OT_import_cameras(_ImportCameras, bpy.types.Operator):
    """Import the cameras of a calibration (COLMAP text or binary, transforms.json, IDR/NeuS
    cameras.npz, Meshroom cameras.sfm, Metashape cameras.xml, Bundler bundle.out, Middlebury
    *_par.txt), each with its photo as background image"""

    bl_idname = "volrecon.import_cameras"
    bl_label = "Import Cameras"

    filepath: bpy.props.StringProperty(subtype="FILE_PATH")


class _ImportFolder(_ImportCameras):
    """The folder form of Import Cameras, under the names scripts called it by before."""

    directory: bpy.props.StringProperty(subtype="DIR_PATH")

    def path(self) -> Path:
        return Path(bpy.path.abspath(self.directory))


class VOLRECON_OT_import_colmap(_ImportFolder, bpy.types.Operator):
    """Import the cameras of a COLMAP model folder (as Import Cameras does)"""

    bl_idname = "volrecon.import_colmap"
    bl_label = "Import COLMAP Cameras"


class VOLRECON_OT_import_middlebury(_ImportFolder, bpy.types.Operator):
    """Import the cameras of a Middlebury *_par.txt folder (as Import Cameras does)"""

    bl_idname = "volrecon.import_middlebury"
    bl_label = "Import Middlebury Cameras"


class VOLRECON_OT_auto_box(bpy.types.Operator):
    """Find the reconstruction box from a coarse visual hull of the views, as a wire cube to edit"""

    bl_idname = "volrecon.auto_box"
    bl_label = "Auto Box"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        try:
            obj, (lo, hi) = scene_io.auto_box_object(context.scene, scene_io.Options.from_settings(context.scene.volrecon))
        except vr.InputError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        size = " x ".join(f"{v:.3g}" for v in hi - lo)
        self.report({"INFO"}, f"{obj.name}: {size}")
        return {"FINISHED"}


class VOLRECON_OT_preview_mask(bpy.types.Operator):
    """Show the mask of the active camera's view (or the footage's current frame) in the Image editor,
    as the chosen mask source makes it, before running"""

    bl_idname = "volrecon.preview_mask"
    bl_label = "Preview Mask"

    def execute(self, context):
        try:
            image, name = scene_io.preview_mask(context.scene, scene_io.Options.from_settings(context.scene.volrecon))
        except vr.InputError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        for area in context.screen.areas if context.screen else ():
            if area.type == "IMAGE_EDITOR":
                area.spaces.active.image = image
                break
        self.report({"INFO"}, f"Mask of {name} in image {image.name!r}")
        return {"FINISHED"}


class VOLRECON_OT_import_sequence(bpy.types.Operator):
    """Import the meshes `volrecon sequence` wrote (a folder with sequence.json) as one object that
    plays them, a frame each, from the scene's start frame"""

    bl_idname = "volrecon.import_sequence"
    bl_label = "Import Sequence"
    bl_options = {"REGISTER", "UNDO"}

    directory: bpy.props.StringProperty(subtype="DIR_PATH")

    def execute(self, context):
        try:
            obj = sequence.import_sequence(context.scene, Path(bpy.path.abspath(self.directory)))
        except vr.InputError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        frames = len(json.loads(obj[sequence.SEQUENCE_KEY])["meshes"])
        self.report({"INFO"}, f"{obj.name}: {frames} frames from frame {context.scene.frame_start}")
        return {"FINISHED"}

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}


class VOLRECON_OT_reconstruct_sequence(bpy.types.Operator):
    """Reconstruct every frame of the Folder's sequence (subfolders of views, or frames/ beside one
    camera model) on a local Dask cluster, then import the frames as one object that plays them"""

    bl_idname = "volrecon.reconstruct_sequence"
    bl_label = "Reconstruct Sequence"
    bl_options = {"REGISTER", "UNDO"}

    _timer = None
    _thread = None

    def execute(self, context):
        s = context.scene.volrecon
        try:
            obj, doc = sequence.run_sequence(context.scene, scene_io.Options.from_settings(s), folder=s.folder,
                                             out=s.sequence_out, workers=s.sequence_workers)
        except vr.InputError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, _sequence_summary(obj, doc))
        return {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        import threading

        s = context.scene.volrecon
        options = scene_io.Options.from_settings(s)
        self._state = {"ended": 0, "total": None, "doc": None, "error": None}
        self._cancel = threading.Event()
        folder, out = Path(bpy.path.abspath(s.folder)), Path(bpy.path.abspath(s.sequence_out))
        workers = s.sequence_workers

        def run():  # no bpy here: the frames run on the cluster, the import waits for the main thread
            try:
                self._state["doc"] = sequence.reconstruct_frames(
                    options, folder=folder, out=out, workers=workers,
                    progress=lambda entry: self._state.update(ended=self._state["ended"] + 1),
                    cancel=self._cancel.is_set)
            except BaseException as exc:
                self._state["error"] = exc

        try:
            self._state["total"] = len(vr.sequence_frames(folder))
        except vr.InputError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self._thread = threading.Thread(target=run, daemon=True, name="volrecon-sequence")
        self._thread.start()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            self._cancel.set()
        elif event.type != "TIMER":
            return {"PASS_THROUGH"}
        if self._thread.is_alive():
            context.workspace.status_text_set(
                f"volrecon: sequence, {self._state['ended']} of {self._state['total']} frames  (Esc to cancel)")
            return {"RUNNING_MODAL"}
        context.window_manager.event_timer_remove(self._timer)
        context.workspace.status_text_set(None)
        error = self._state["error"]
        if isinstance(error, vr.Cancelled):
            self.report({"WARNING"}, f"{error}; run again to go on from them")
            return {"CANCELLED"}
        if isinstance(error, vr.InputError):
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        if error is not None:
            raise error
        try:
            obj = sequence.import_sequence(context.scene, Path(bpy.path.abspath(context.scene.volrecon.sequence_out)))
        except vr.InputError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, _sequence_summary(obj, self._state["doc"]))
        return {"FINISHED"}


def _sequence_summary(obj, doc: dict) -> str:
    counts = {s: sum(1 for f in doc["frames"] if f["status"] == s) for s in ("done", "skipped", "failed")}
    failed = [f"{f['frame']}: {f['error']}" for f in doc["frames"] if f["status"] == "failed"]
    return (f"{obj.name}: {counts['done']} frames done, {counts['skipped']} already there, {counts['failed']} failed"
            + (f" ({'; '.join(failed[:3])})" if failed else ""))


# Resolution, faces and texture of each preset: a quick look, and the result to keep.
PRESETS = {"DRAFT": {"resolution": 96, "faces": 20000, "texture": "0"},
           "FINAL": {"resolution": 256, "faces": 100000, "texture": "4096"}}
PRESET_BUTTONS = (("DRAFT", "Draft"), ("FINAL", "Final"))


class VOLRECON_OT_apply_preset(bpy.types.Operator):
    """Set the resolution, the face count and the texture for a quick look (Draft) or a result to keep (Final)"""

    bl_idname = "volrecon.apply_preset"
    bl_label = "Apply Preset"
    bl_options = {"REGISTER", "UNDO"}

    preset: bpy.props.EnumProperty(name="Preset", items=[
        ("DRAFT", "Draft", "Resolution 96, 20k faces, vertex colours: seconds"),
        ("FINAL", "Final", "Resolution 256, 100k faces, a 4k texture: minutes on a CPU")])

    def execute(self, context):
        s = context.scene.volrecon
        for name, value in PRESETS[self.preset].items():
            setattr(s, name, value)
        return {"FINISHED"}


class VOLRECON_OT_select_camera(bpy.types.Operator):
    """Select this camera and make it the active one (to look through it: Numpad 0)"""

    bl_idname = "volrecon.select_camera"
    bl_label = "Select Camera"
    bl_options = {"REGISTER", "UNDO"}

    camera: bpy.props.StringProperty(name="Camera")

    def execute(self, context):
        cam = bpy.data.objects.get(self.camera)
        if cam is None or cam.type != "CAMERA":
            self.report({"ERROR"}, f"no camera named {self.camera!r} in this file")
            return {"CANCELLED"}
        for obj in context.view_layer.objects:
            obj.select_set(False)
        cam.select_set(True)
        context.view_layer.objects.active = cam
        context.scene.camera = cam
        return {"FINISHED"}


def report_of(obj) -> dict | None:
    raw = obj.get(scene_io.REPORT_KEY) if obj is not None else None
    return json.loads(raw) if raw else None


CLASSES = [VOLRECON_OT_reconstruct, VOLRECON_OT_import_cameras, VOLRECON_OT_import_colmap,
           VOLRECON_OT_import_middlebury, VOLRECON_OT_auto_box,
           VOLRECON_OT_preview_mask, VOLRECON_OT_import_sequence, VOLRECON_OT_reconstruct_sequence,
           VOLRECON_OT_apply_preset, VOLRECON_OT_select_camera]
