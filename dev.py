#!/usr/bin/env python3.11
"""Project entry points that set themselves up: ``python3.11 dev.py demo`` and ``python3.11 dev.py test``.

The first run makes .venv and installs requirements.txt; later runs reuse it while that file is
unchanged. The solver runs from native/ on PYTHONPATH, so the extension test can check that an
installed extension brings its own copy.
"""

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
PY = VENV / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def ensure_env() -> None:
    if sys.version_info[:2] != (3, 11):
        sys.exit(f"volrecon needs Python 3.11 (Blender's), this is {sys.version.split()[0]}: run it with python3.11")
    req = (ROOT / "requirements.txt").read_bytes()
    stamp = VENV / ".volrecon-installed"
    digest = hashlib.sha256(req).hexdigest()
    if stamp.exists() and stamp.read_text() == digest and PY.exists():
        return
    if not PY.exists():
        print("creating .venv (first run only)", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    pip = [str(PY), "-m", "pip", "install", "--disable-pip-version-check", "-q"]
    print("installing requirements into .venv (first run takes a few minutes: bpy is large)", flush=True)
    subprocess.run(pip + ["-r", str(ROOT / "requirements.txt")], check=True)
    stamp.write_text(digest)


def main(argv) -> int:
    if not argv or argv[0] not in ("demo", "test", "bench", "python"):
        print(__doc__)
        print("commands: demo [--scene suzanne|sphere] | test [pytest args] | bench [args] | python [args]")
        return 2
    ensure_env()
    cmd, rest = argv[0], argv[1:]
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + str(ROOT / "native")}
    if cmd == "demo":
        args = [str(ROOT / "sample_scenes" / "demo.py")] + rest
    elif cmd == "test":
        args = ["-m", "pytest", str(ROOT / "tests")] + rest
    elif cmd == "bench":
        args = ["-m", "bench"] + rest
    else:
        args = rest
    # "python" runs the user's command where the user is, so relative paths mean what they typed.
    cwd = os.getcwd() if cmd == "python" else ROOT
    return subprocess.run([str(PY)] + args, cwd=cwd, env=env).returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
