"""A non-editable install into a fresh virtual environment, then the bundled data from an empty folder.

    python benchmarks/clean_install.py [--keep DIR]

Builds a new venv, ``pip install`` the repository (the core only, no extras), checks that none of
dask, distributed, pyarrow, OpenCV, Numba or MuJoCo came with it, and runs ``vservo problems``,
``vservo compare --suite seed`` and ``vservo bench --steps 30`` from an empty folder, printing each
command's exit code and wall time. Needs the package index (the core is about 1 GB installed).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OPTIONAL = ("dask", "distributed", "pyarrow", "opencv-python-headless", "numba", "mujoco")


def run(cmd: list[str], cwd: Path) -> tuple[int, float, str]:
    t0 = time.perf_counter()
    out = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    return out.returncode, time.perf_counter() - t0, (out.stdout + out.stderr)[-400:]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--keep", type=Path, help="build the venv here and keep it (default: a temporary folder)")
    args = ap.parse_args()
    base = args.keep or Path(tempfile.mkdtemp(prefix="vservo-clean-"))
    venv, empty = base / "venv", base / "empty"
    empty.mkdir(parents=True, exist_ok=True)
    steps = [("venv", [sys.executable, "-m", "venv", str(venv)]),
             ("pip install .", [str(venv / "bin" / "pip"), "install", "--quiet", str(ROOT)])]
    ok = True
    for name, cmd in steps:
        code, wall, tail = run(cmd, empty)
        print(f"{name:<28} exit {code}  {wall:7.1f} s")
        if code:
            print(tail)
            return 1
    listed = subprocess.run([str(venv / "bin" / "pip"), "list", "--format=freeze"], capture_output=True, text=True)
    present = [n for n in OPTIONAL if any(line.lower().startswith(n + "==") for line in listed.stdout.splitlines())]
    print(f"optional packages installed with the core: {present or 'none'}")
    ok &= not present
    vservo = str(venv / "bin" / "vservo")
    for name, cmd in (("vservo problems", [vservo, "problems"]),
                      ("vservo compare --suite seed", [vservo, "compare", "--suite", "seed", "--out", "seed-report"]),
                      ("vservo bench --steps 30", [vservo, "bench", "--steps", "30"])):
        code, wall, tail = run(cmd, empty)
        print(f"{name:<28} exit {code}  {wall:7.1f} s")
        ok &= code == 0
        if code:
            print(tail)
    print(f"in {base}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
