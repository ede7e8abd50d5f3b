"""Settings of a reconstruction, kept on the scene."""

import bpy

import volrecon as vr

METHODS = vr.methods()
# The Method menu says when to pick each (the solver's descriptions say what each computes).
WHEN_TO_USE = {
    "visual_hull": "Clean masks from all around: the fastest, and never loses a part any view shows; "
                   "hollows no silhouette reveals (a cup's inside) stay filled",
    "convex": "A closed object seen from all around, with textured photos: fills in what the silhouettes "
              "miss and smooths the surface; slower",
    "graph_cut": "A surface seen from one side (a relief, a facade), or a closed object with textured photos: "
                 "a smooth surface through the photos' agreement",
    "space_carving": "A coloured model of what the photos agree on (the photo hull): voxels, no smoothing; "
                     "needs good colour agreement between photos",
}
METHOD_ITEMS = [(name, m.label, WHEN_TO_USE.get(name, m.description)) for name, m in METHODS.items()]
# Choices whose plain names would read as something else in the panel (graph cut's "convex"
# smoothing is not the Convex method): (method, option, choice) -> (label, description).
CHOICE_TEXT = {
    ("graph_cut", "smoothing", "convex"): ("Smooth Slopes", "Slopes come out smooth, without spurious steps "
                                                            "(the paper's convex smoothness term, Fig. 5)"),
    ("graph_cut", "smoothing", "linear"): ("Staircase", "The plain first graph: slopes may come out as "
                                                        "staircases (Fig. 3)"),
}
VOXEL_ITEMS = [
    ("NONE", "None", "The surface mesh only"),
    ("POINTS", "Points", "Also a point per surface voxel, coloured"),
    ("CUBES", "Cubes", "Also a cube per surface voxel, coloured"),
]

DEVICE_ITEMS = [("auto", "Auto", "The preferences' device (there: CUDA when a GPU is present, else CPU)"),
                ("cpu", "CPU", "Every core of this machine's processor: always there, slower than a GPU"), ("cuda", "CUDA", "The GPU; without one, or short of its memory, the CPU with a warning")]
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


def shown_options(method: str) -> list[tuple[str, object, dict]]:
    """(option name, default, metadata) of the options the panel shows for ``method``."""
    return [spec for spec in METHODS[method].Options.specs() if spec[2]["shown"]]


def property_name(method: str, option: str) -> str:
    """The scene property that keeps a shown option: ``space_carving_threshold``."""
    return f"{method}_{option}"


def _option_properties(method: str) -> dict:
    """Blender properties for the options ``method`` shows, from their metadata: a pair of view
    indices becomes two camera pickers (``..._a``, ``..._b``)."""
    out = {}
    m = METHODS[method]
    for name, default, meta in shown_options(method):
        label = meta["label"] or name.replace("_", " ").title()
        description = f"{m.label}: {meta['help']}"
        prop = property_name(method, name)
        kind = meta["kind"]
        if kind == "pair":
            for end in ("a", "b"):
                out[f"{prop}_{end}"] = bpy.props.PointerProperty(
                    name=f"{label} {end.upper()}", type=bpy.types.Object, poll=_is_camera,
                    description=description + " (empty: chosen for you)")
        elif meta["choices"]:
            items = [(c, *CHOICE_TEXT.get((method, name, c), (c.replace("_", " ").title(), description)))
                     for c in meta["choices"]]
            out[prop] = bpy.props.EnumProperty(name=label, items=items, default=default, description=description)
        elif kind == "bool":
            out[prop] = bpy.props.BoolProperty(name=label, default=default, description=description)
        elif kind in ("int", "float") and default is not None:
            bounds = {k: v for k, v in (("min", meta["low"]), ("max", meta["high"])) if v is not None}
            make = bpy.props.IntProperty if kind == "int" else bpy.props.FloatProperty
            out[prop] = make(name=label, default=default, description=description, **bounds)
        else:
            raise TypeError(f"{method} option {name}: the panel cannot show a {kind} option without a default")
    return out


class VOLRECON_PG_settings(bpy.types.PropertyGroup):
    method: bpy.props.EnumProperty(name="Method", items=METHOD_ITEMS, default="visual_hull",
                                   description="How the object is found from the views (hover an entry: when to use it)")
    voxels: bpy.props.EnumProperty(name="Voxels", items=VOXEL_ITEMS, default="NONE",
                                   description="Space Carving: also show the coloured voxels for inspection")
    resolution: bpy.props.IntProperty(name="Resolution", description="Voxels along the box's longest side",
                                      default=128, min=8, soft_max=512)
    box: bpy.props.PointerProperty(name="Box", type=bpy.types.Object, poll=_is_mesh,
                                   description="A cube object bounding the object to reconstruct")
    device: bpy.props.EnumProperty(name="Device", items=DEVICE_ITEMS, default="auto",
                                   description="Where the run computes")
    keep_pieces: bpy.props.BoolProperty(name="Keep Stray Pieces", default=False,
                                        description="Keep the result's pieces that fewer than half the views see "
                                                    "(dropped otherwise)")
    faces: bpy.props.IntProperty(name="Faces", default=0, min=0, soft_max=200000,
                                 description="Decimate the mesh to about this many faces before it is coloured "
                                             "(0 keeps every face marching cubes makes)")
    texture: bpy.props.EnumProperty(
        name="Texture", default="0", description="Texels a side of a texture baked from the photos",
        items=[("0", "None", "Vertex colours only")] + [(str(n), f"{n // 1024}k" if n >= 1024 else str(n),
                                                          f"Bake a {n}x{n} texture from the photos onto a UV atlas "
                                                          "(decimate first: an atlas of a dense mesh takes long)")
                                                         for n in (512, 1024, 2048, 4096, 8192)])
    source: bpy.props.EnumProperty(name="Views", items=SOURCE_ITEMS, default="RENDER",
                                   description="Where each camera's photo comes from")
    selected_only: bpy.props.BoolProperty(name="Selected Cameras Only", default=False,
                                          description="Use only the selected cameras (all cameras otherwise)")
    folder: bpy.props.StringProperty(name="Folder", subtype="DIR_PATH",
                                     description="Image Folder: the photos, matched to the cameras by name "
                                                 "(or a sequence of frames)")
    sequence_out: bpy.props.StringProperty(name="Sequence Output", subtype="DIR_PATH", default="//sequence",
                                           description="A sequence folder's run: where each frame's mesh and report "
                                                       "go (a second run skips the frames already there)")
    sequence_workers: bpy.props.IntProperty(name="Workers", default=2, min=1, soft_max=16,
                                            description="A sequence folder's run: frames at once, each on a worker "
                                                        "process of a local Dask cluster")
    mask_mode: bpy.props.EnumProperty(name="Masks", items=MASK_ITEMS, default="ALPHA",
                                      description="Where each view's silhouette comes from")
    threshold: bpy.props.FloatProperty(name="Threshold", default=0.19, min=0.0, max=1.0,
                                       description="Threshold masks: a pixel is object where its brightest colour "
                                                   "channel is above this (0 black, 1 white)")
    dilate: bpy.props.IntProperty(name="Dilate", default=10, min=0, soft_max=50, subtype="PIXEL",
                                  description="Threshold masks: grow the object by this many pixels, so dark "
                                              "parts at its edge are kept (holes are filled after)")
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


for _method in METHODS:
    VOLRECON_PG_settings.__annotations__.update(_option_properties(_method))

CLASSES = [VOLRECON_PG_settings]


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.volrecon = bpy.props.PointerProperty(type=VOLRECON_PG_settings)


def unregister():
    del bpy.types.Scene.volrecon
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
