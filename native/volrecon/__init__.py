"""volrecon: volumetric reconstruction of an object from calibrated views.

>>> import volrecon as vr
>>> views = vr.load_views("sample:sphere")
>>> res = vr.reconstruct(views, method="visual_hull", resolution=128)
"""

from .errors import Cancelled, InputError
from .hull import auto_box
from .loaders import load_views, save_views
from .reconstruct import METHODS, Result, reconstruct
from .viewset import ViewSet

__version__ = "0.1.0"
__all__ = ["Cancelled", "InputError", "METHODS", "Result", "ViewSet", "auto_box", "load_views", "reconstruct",
           "save_views", "__version__"]
