"""The one Reconstruct operator: modal with progress and Esc in the UI, synchronous headless."""

from __future__ import annotations

import json
import threading

import bpy

import volrecon as vr

from . import scene_io


def _summary(report: dict) -> str:
    m = report.get("metrics", {})
    return (f"{report['mesh']['faces']} faces, silhouette IoU min {m.get('silhouette_iou_min', 0):.3f}, "
            f"{report['seconds']['total']:.2f} s on {report['device']}")


class VOLRECON_OT_reconstruct(bpy.types.Operator):
    """Reconstruct a mesh from the scene's cameras and their views"""

    bl_idname = "volrecon.reconstruct"
    bl_label = "Reconstruct"
    bl_options = {"REGISTER", "UNDO"}

    _timer = None
    _steps = None
    _thread = None
    _state = None

    def execute(self, context):
        options = scene_io.Options.from_settings(context.scene.volrecon)
        try:
            _, report = scene_io.reconstruct_scene(context.scene, options)
        except vr.InputError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, _summary(report))
        return {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        options = scene_io.Options.from_settings(context.scene.volrecon)
        self._state = {"options": options, "fraction": 0.0, "stage": "views", "cancel": False}
        self._steps = scene_io.iter_views(context.scene, options)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.progress_begin(0, 100)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _solve(self, views):
        st = self._state
        try:
            st["result"] = scene_io.solve_views(views, st["options"], progress=self._progress,
                                                cancel=lambda: st["cancel"])
        except BaseException as exc:  # handed to the main thread, which reports or re-raises it
            st["error"] = exc

    def _progress(self, fraction, stage):
        self._state["fraction"], self._state["stage"] = fraction, stage

    def _finish(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)

    def modal(self, context, event):
        st = self._state
        if event.type == "ESC":
            st["cancel"] = True
        if event.type != "TIMER" and not st["cancel"]:
            return {"PASS_THROUGH"}
        try:
            if self._thread is None:
                if st["cancel"]:
                    raise vr.Cancelled("cancelled")
                step = next(self._steps)
                if isinstance(step, vr.ViewSet):
                    self._thread = threading.Thread(target=self._solve, args=(step,), daemon=True)
                    self._thread.start()
                else:
                    st["fraction"], st["stage"] = 0.3 * step, "rendering views"
            elif not self._thread.is_alive():
                if "error" in st:
                    raise st["error"]
                scene_io.place_result(context.scene, st["result"], voxels=st["options"].voxels)
                self._finish(context)
                self.report({"INFO"}, _summary(st["result"].report))
                return {"FINISHED"}
        except vr.Cancelled:
            self._steps.close()
            if self._thread is not None:
                self._thread.join()
            self._finish(context)
            self.report({"WARNING"}, "Reconstruction cancelled; the scene is unchanged")
            return {"CANCELLED"}
        except vr.InputError as exc:
            self._steps.close()
            self._finish(context)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except BaseException:
            # Anything else is a bug: take the timer and progress bar down, then let it raise.
            self._steps.close()
            self._finish(context)
            raise
        frac = st["fraction"] if self._thread is None else 0.3 + 0.7 * st["fraction"]
        context.window_manager.progress_update(int(100 * frac))
        context.workspace.status_text_set(f"volrecon: {st['stage']} {100 * frac:.0f}%  (Esc to cancel)")
        return {"RUNNING_MODAL"}


class _ImportCameras:
    """Import the cameras of a calibration folder, each with its photo as background image."""

    bl_options = {"REGISTER", "UNDO"}

    directory: bpy.props.StringProperty(subtype="DIR_PATH")

    def execute(self, context):
        try:
            cams = self.importer(context.scene, bpy.path.abspath(self.directory))
        except vr.InputError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Imported {len(cams)} cameras")
        return {"FINISHED"}

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}


class VOLRECON_OT_import_middlebury(_ImportCameras, bpy.types.Operator):
    """Import the cameras of a Middlebury *_par.txt folder, each with its photo as background"""

    bl_idname = "volrecon.import_middlebury"
    bl_label = "Import Middlebury Cameras"
    importer = staticmethod(scene_io.import_middlebury)


class VOLRECON_OT_import_colmap(_ImportCameras, bpy.types.Operator):
    """Import the cameras of a COLMAP text model (cameras.txt, images.txt; photos in images/), each with
    its photo as background"""

    bl_idname = "volrecon.import_colmap"
    bl_label = "Import COLMAP Cameras"
    importer = staticmethod(scene_io.import_colmap)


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


def report_of(obj) -> dict | None:
    raw = obj.get(scene_io.REPORT_KEY) if obj is not None else None
    return json.loads(raw) if raw else None


CLASSES = [VOLRECON_OT_reconstruct, VOLRECON_OT_import_middlebury, VOLRECON_OT_import_colmap, VOLRECON_OT_auto_box]
