"""volrecon: volumetric reconstruction of an object from calibrated views.

>>> import volrecon as vr
>>> views = vr.load_views("sample:sphere")
>>> res = vr.reconstruct(views, method="visual_hull", resolution=128)
"""

from .errors import Cancelled, EmptyResult, InputError
from .hull import auto_box
from .formats import load_views, save_views
from .methods import get_method, methods
from .reconstruct import METHODS, Plan, Result, memory_estimate, method_options, plan_run, reconstruct
from .sequence import reconstruct_sequence, sequence_frames
from .viewset import CameraSet, ViewSet

__version__ = "0.1.0"
__all__ = ["CameraSet", "Cancelled", "EmptyResult", "InputError", "METHODS", "Plan", "Result", "ViewSet", "auto_box", "get_method",
           "load_views", "memory_estimate", "method_options", "methods", "plan_run", "reconstruct", "reconstruct_sequence",
           "save_views", "sequence_frames", "__version__"]
