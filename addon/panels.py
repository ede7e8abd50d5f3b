"""The Reconstruct tab of the 3D view's sidebar."""

import bpy

from .operators import PRESET_BUTTONS, report_of, running_state
from .sequence import is_sequence
from .properties import METHODS, property_name, shown_options


class VOLRECON_PT_reconstruct(bpy.types.Panel):
    bl_label = "Reconstruct"
    bl_idname = "VOLRECON_PT_reconstruct"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Reconstruct"

    def draw(self, context):
        s = context.scene.volrecon
        layout = self.layout
        layout.use_property_split = True
        row = layout.row(align=True)
        for preset, label in PRESET_BUTTONS:
            row.operator("volrecon.apply_preset", text=label).preset = preset
        layout.prop(s, "method")
        layout.prop(s, "resolution")
        row = layout.row(align=True)
        row.prop(s, "box")
        row.operator("volrecon.auto_box", text="", icon="CUBE")
        layout.prop(s, "device")
        layout.prop(s, "source")
        layout.prop(s, "selected_only")
        if s.source in ("FOLDER", "BACKGROUND", "FOOTAGE"):
            if s.source == "FOLDER":
                layout.prop(s, "folder")
                if is_sequence(s.folder):
                    box = layout.box()
                    box.label(text="The folder holds a sequence of frames", icon="RENDER_ANIMATION")
                    box.prop(s, "sequence_out")
                    box.prop(s, "sequence_workers")
                    box.operator("volrecon.reconstruct_sequence", icon="RENDER_ANIMATION")
            elif s.source == "FOOTAGE":
                layout.prop(s, "frame_step")
            layout.prop(s, "mask_mode")
            if s.mask_mode == "THRESHOLD":
                layout.prop(s, "threshold")
                layout.prop(s, "dilate")
            elif s.mask_mode == "CHROMA":
                layout.prop(s, "key_color")
                layout.prop(s, "key_tolerance")
            elif s.mask_mode == "DATABLOCK":
                layout.prop(s, "mask_datablock")
        # Render Cameras too: the active camera rendered, its alpha as the mask.
        layout.operator("volrecon.preview_mask", icon="MOD_MASK")
        running = running_state()
        if running is not None:
            layout.progress(factor=running["progress"], text=f"{running['stage']} (Esc to cancel)")
        layout.operator("volrecon.reconstruct", icon="MESH_ICOSPHERE")
        layout.operator("volrecon.import_cameras", icon="OUTLINER_OB_CAMERA")
        layout.operator("volrecon.import_sequence", icon="RENDER_ANIMATION")


def _settings_layout(panel, context):
    """The scene's settings and a sub-panel's layout, its properties split label | value."""
    layout = panel.layout
    layout.use_property_split = True
    return context.scene.volrecon, layout


class _SubPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Reconstruct"
    bl_parent_id = "VOLRECON_PT_reconstruct"


class VOLRECON_PT_method_options(_SubPanel, bpy.types.Panel):
    bl_label = "Method Options"
    bl_idname = "VOLRECON_PT_method_options"

    def draw(self, context):
        s, layout = _settings_layout(self, context)
        layout.label(text=METHODS[s.method].label)
        for name, _, meta in shown_options(s.method):
            prop = property_name(s.method, name)
            for p in ((prop + "_a", prop + "_b") if meta["kind"] == "pair" else (prop,)):
                layout.prop(s, p)
        if METHODS[s.method].makes_voxels:
            layout.prop(s, "voxels")


class VOLRECON_PT_output(_SubPanel, bpy.types.Panel):
    bl_label = "Output"
    bl_idname = "VOLRECON_PT_output"

    def draw(self, context):
        s, layout = _settings_layout(self, context)
        layout.prop(s, "faces")
        layout.prop(s, "texture")
        layout.prop(s, "keep_pieces")


# The cameras the result agrees with least, listed under it.
WORST_CAMERAS = 3


class VOLRECON_PT_result(_SubPanel, bpy.types.Panel):
    bl_label = "Result"
    bl_idname = "VOLRECON_PT_result"

    @classmethod
    def poll(cls, context):
        return report_of(context.scene.volrecon.result) is not None

    def draw(self, context):
        s = context.scene.volrecon
        report = report_of(s.result)
        if not report:
            return
        box = self.layout
        box.label(text=f"{s.result.name}: {report['mesh']['faces']} faces, grid {report['grid']}")
        m = report.get("metrics", {})
        box.label(text=f"Silhouette IoU min {m.get('silhouette_iou_min', 0):.3f} "
                       f"mean {m.get('silhouette_iou_mean', 0):.3f}")
        found = report.get("pieces")
        if found:
            box.label(text=f"Pieces: {found['count'] - found['dropped']} kept, {found['dropped']} dropped")
        energy = report.get("energy")
        if energy:
            box.label(text=f"Energy gap {energy['gap']:.2f} after {energy['iterations']} iterations")
        carved = report.get("carved")
        if carved:
            box.label(text=f"Carved {carved['carved_voxels']} of {carved['start_voxels']} voxels "
                           f"in {carved['rounds']} rounds")
        decimated = report.get("decimation")
        if decimated:
            box.label(text=f"Decimated from {decimated['faces_before']} faces, error "
                           f"{decimated['error']['p95_voxels']:.2f} voxels (95th percentile)")
        texture = report.get("texture")
        if texture:
            box.label(text=f"Texture {texture['size']}x{texture['size']}, {100 * texture['coverage']:.0f}% of it covered")
        box.label(text=f"{report['seconds']['total']:.2f} s on {report['device']}")
        for warning in report.get("warnings", ()):
            box.label(text=warning, icon="ERROR")
        suspects = {v["camera"]: v for v in report.get("suspect_views", ())}
        worst = sorted(m.get("per_view", ()), key=lambda v: v["silhouette_iou"])[:WORST_CAMERAS]
        if worst or suspects:
            box.label(text="Cameras it agrees with least (click to select):")
        for view in list(suspects.values()) + [v for v in worst if v["camera"] not in suspects]:
            row = box.row()
            advice = f", {suspects[view['camera']]['advice']}" if view["camera"] in suspects else ""
            row.operator("volrecon.select_camera", text=f"{view['camera']}: IoU {view['silhouette_iou']:.3f}{advice}",
                         icon="ERROR" if advice else "CAMERA_DATA").camera = view["camera"]


CLASSES = [VOLRECON_PT_reconstruct, VOLRECON_PT_method_options, VOLRECON_PT_output, VOLRECON_PT_result]
