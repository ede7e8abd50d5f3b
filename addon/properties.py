"""Settings of a reconstruction, kept on the scene."""

import bpy

METHOD_ITEMS = [
    ("visual_hull", "Visual Hull", "Intersection of the silhouette cones"),
    ("convex", "Convex", "Silhouette-consistent minimal surface weighted by photo-consistency (Kolev & Cremers): "
     "recovers concavities the silhouettes miss"),
    ("space_carving", "Space Carving", "The photo hull (Kutulakos & Seitz): carves every voxel whose colours "
     "disagree between the cameras that see it; a coloured model with no smoothing"),
    ("graph_cut", "Graph Cut", "Globally minimal surface by an exact min-cut (Paris, Sillion & Quan): for cameras "
     "on one side (a wall, a face, a short sweep), or around the object through a volumetric graph"),
]
FORMULATION_ITEMS = [
    ("auto", "Auto", "Height field when every camera is on one side of the box, volumetric otherwise"),
    ("height_field", "Height Field", "Open surface seen from one side, reconstructed front to back in passes"),
    ("volumetric", "Volumetric", "Closed surface around the object, inside its visual hull"),
]
SMOOTHING_ITEMS = [
    ("convex", "Convex", "Smooth slopes without spurious steps (the paper's convex term)"),
    ("linear", "Linear", "The plain first graph: slopes may come out as staircases"),
]
CARVING_START_ITEMS = [
    ("hull", "Visual Hull", "Carve the visual hull (the masks are used)"),
    ("box", "Box", "Carve the whole box from the photos alone: segments an object whose background changes "
     "between photos"),
]
VOXEL_ITEMS = [
    ("NONE", "None", "The surface mesh only"),
    ("POINTS", "Points", "Also a point per surface voxel, coloured"),
    ("CUBES", "Cubes", "Also a cube per surface voxel, coloured"),
]
PROJECTION_ITEMS = [
    ("euclidean", "Euclidean", "Exact projection onto the silhouette constraints (Dykstra)"),
    ("iterative", "Iterative", "Faster sequential projection, one view after another"),
]
DEVICE_ITEMS = [("auto", "Auto", "The preferences' device (there: CUDA when a GPU is present, else CPU)"),
                ("cpu", "CPU", ""), ("cuda", "CUDA", "The GPU; without one, or short of its memory, the CPU with a warning")]
SOURCE_ITEMS = [
    ("RENDER", "Render Cameras", "Render each camera with Cycles; the alpha channel is the mask"),
    ("FOLDER", "Image Folder", "Photos in a folder, matched to cameras by name"),
    ("BACKGROUND", "Camera Backgrounds", "Each camera's background image, as photogrammetry importers set them up"),
    ("FOOTAGE", "Footage", "The active camera over the frame range (keyframed or solved by the Movie Clip "
     "tracker), its background Movie Clip or image sequence as the frames: every k-th frame is a view"),
]
MASK_ITEMS = [
    ("ALPHA", "Alpha", "The photo's alpha channel"),
    ("MASK_FILE", "Mask Image", "A mask beside each photo, named <photo>_mask.png or in masks/<photo>.png"),
    ("THRESHOLD", "Threshold", "Bright object on a dark background: threshold, then dilate"),
    ("CHROMA", "Chroma Key", "Object before a coloured screen: keyed in HSV, the largest region kept, "
     "its outline left unknown"),
    ("DATABLOCK", "Mask Datablock", "A rotoscoped Mask (Movie Clip editor) drawn at each footage frame; "
     "its feather is left unknown"),
]


def _is_mesh(self, obj):
    return obj.type == "MESH"


def _is_camera(self, obj):
    return obj.type == "CAMERA"


class VOLRECON_PG_settings(bpy.types.PropertyGroup):
    method: bpy.props.EnumProperty(name="Method", items=METHOD_ITEMS, default="visual_hull")
    projection: bpy.props.EnumProperty(name="Projection", items=PROJECTION_ITEMS, default="euclidean",
                                       description="How the convex method keeps every silhouette")
    carving_threshold: bpy.props.FloatProperty(
        name="Color Threshold", default=0.15, min=0.001, soft_max=0.5,
        description="Space Carving: a voxel whose colours differ by more than this standard deviation "
                    "(per channel, 0-1) between the cameras that see it is carved")
    carving_start: bpy.props.EnumProperty(name="Start", items=CARVING_START_ITEMS, default="hull")
    graph_cut_formulation: bpy.props.EnumProperty(name="Formulation", items=FORMULATION_ITEMS, default="auto")
    graph_cut_smoothing: bpy.props.EnumProperty(name="Smoothing", items=SMOOTHING_ITEMS, default="convex")
    reference_a: bpy.props.PointerProperty(
        name="Reference A", type=bpy.types.Object, poll=_is_camera,
        description="Graph Cut: one of the two cameras that set the voxel layout (empty: the two farthest apart)")
    reference_b: bpy.props.PointerProperty(
        name="Reference B", type=bpy.types.Object, poll=_is_camera,
        description="Graph Cut: the other reference camera (empty: the two farthest apart)")
    voxels: bpy.props.EnumProperty(name="Voxels", items=VOXEL_ITEMS, default="NONE",
                                   description="Space Carving: also show the coloured voxels for inspection")
    resolution: bpy.props.IntProperty(name="Resolution", description="Voxels along the box's longest side",
                                      default=128, min=8, soft_max=512)
    box: bpy.props.PointerProperty(name="Box", type=bpy.types.Object, poll=_is_mesh,
                                   description="A cube object bounding the object to reconstruct")
    device: bpy.props.EnumProperty(name="Device", items=DEVICE_ITEMS, default="auto")
    source: bpy.props.EnumProperty(name="Views", items=SOURCE_ITEMS, default="RENDER")
    selected_only: bpy.props.BoolProperty(name="Selected Cameras Only", default=False,
                                          description="Use only the selected cameras (all cameras otherwise)")
    folder: bpy.props.StringProperty(name="Folder", subtype="DIR_PATH")
    mask_mode: bpy.props.EnumProperty(name="Masks", items=MASK_ITEMS, default="ALPHA")
    threshold: bpy.props.FloatProperty(name="Threshold", default=0.19, min=0.0, max=1.0)
    dilate: bpy.props.IntProperty(name="Dilate", default=10, min=0, soft_max=50)
    key_color: bpy.props.FloatVectorProperty(name="Screen Color", subtype="COLOR", size=3, min=0.0, max=1.0,
                                             default=(0.1, 0.75, 0.15),
                                             description="Chroma key: the colour of the screen behind the object")
    key_tolerance: bpy.props.FloatProperty(name="Hue Tolerance", default=0.08, min=0.005, max=0.5,
                                           description="Chroma key: how far from the screen's hue still counts as screen")
    frame_step: bpy.props.IntProperty(name="Frame Step", default=1, min=1, soft_max=50,
                                      description="Footage: every k-th frame of the scene's frame range is a view")
    mask_datablock: bpy.props.PointerProperty(name="Mask", type=bpy.types.Mask,
                                              description="The rotoscoped mask of the footage")
    result: bpy.props.PointerProperty(name="Result", type=bpy.types.Object,
                                      description="The object the last run made; a new run replaces its mesh")
    voxel_result: bpy.props.PointerProperty(name="Voxels Result", type=bpy.types.Object,
                                            description="The voxels object the last Space Carving run made")


CLASSES = [VOLRECON_PG_settings]


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.volrecon = bpy.props.PointerProperty(type=VOLRECON_PG_settings)


def unregister():
    del bpy.types.Scene.volrecon
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
