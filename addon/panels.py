"""The Reconstruct tab of the 3D view's sidebar."""

import bpy

from .operators import report_of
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
        layout.prop(s, "method")
        for name, _, meta in shown_options(s.method):
            prop = property_name(s.method, name)
            for p in ((prop + "_a", prop + "_b") if meta["kind"] == "pair" else (prop,)):
                layout.prop(s, p)
        if METHODS[s.method].makes_voxels:
            layout.prop(s, "voxels")
        layout.prop(s, "resolution")
        row = layout.row(align=True)
        row.prop(s, "box")
        row.operator("volrecon.auto_box", text="", icon="CUBE")
        layout.prop(s, "device")
        layout.prop(s, "keep_pieces")
        layout.prop(s, "faces")
        layout.prop(s, "texture")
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
        layout.operator("volrecon.reconstruct", icon="MESH_ICOSPHERE")
        layout.operator("volrecon.import_cameras", icon="OUTLINER_OB_CAMERA")
        layout.operator("volrecon.import_sequence", icon="RENDER_ANIMATION")
        report = report_of(s.result)
        if report:
            box = layout.box()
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
            box.label(text=f"{report['seconds']['total']:.2f} s on {report['device']}")
            for suspect in report.get("suspect_views", ()):
                box.label(text=f"{suspect['camera']}: IoU {suspect['silhouette_iou']:.2f}, {suspect['advice']}",
                          icon="ERROR")


CLASSES = [VOLRECON_PT_reconstruct]
