import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
# The GPU machine gets no ../shared: a carried copy of the dino views is named by VOLRECON_DINO.
DINO = Path(os.environ.get("VOLRECON_DINO", SHARED / "data" / "middlebury" / "dinoSparseRing"))
LEGO = Path(os.environ.get("VOLRECON_LEGO", SHARED / "data" / "nerf_synthetic" / "lego_400"))
# Tests run against the working tree's solver, installed or not.
sys.path.insert(0, str(ROOT / "native"))
# Where tests build scenes and run plain solves. The GPU machine's staged Warp has no CPU
# compiler, so it sets this (and VOLRECON_TEST_DEVICES) to cuda:0.
HOST = os.environ.get("VOLRECON_TEST_HOST_DEVICE", "cpu")
os.environ.setdefault("VOLRECON_KERNEL_CACHE", str(Path.home() / ".cache" / "volrecon" / "warp"))
