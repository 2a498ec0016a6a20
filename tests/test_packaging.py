"""What a non-editable install gets: the wheel carries the bundled problems and sweep specs (read
through importlib.resources), and the core requirements leave the heavy optional parts to extras.

(A full install into a fresh virtual environment, then `vservo problems`, `compare --suite seed` and
`bench` from an empty folder, is benchmarks/clean_install.py: it downloads the core's ~1 GB.)
"""

from __future__ import annotations

import email
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OPTIONAL = ("dask", "distributed", "pyarrow", "opencv-python-headless", "numba", "mujoco")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    # no build isolation: the locked setuptools of .venv builds it, without a download
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet",
                    "-w", str(out), str(ROOT)], check=True, timeout=300, capture_output=True)
    (path,) = out.glob("vservo-*.whl")
    return path


def test_the_wheel_carries_every_problem_and_sweep_spec(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    problems = {p.relative_to(ROOT).as_posix() for p in (ROOT / "problems").glob("*/*.toml")}
    specs = {p.relative_to(ROOT).as_posix() for p in (ROOT / "sweeps").glob("*.toml")}
    assert problems and specs
    assert {f"vservo/{p}" for p in problems | specs} <= names
    assert not [n for n in names if "/generate/" in n]  # the generator scripts are not package data
    assert "vservo/__main__.py" in names and "vservo/py.typed" in names


def test_the_core_requirements_leave_the_optional_parts_to_extras(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as z:
        meta_name = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        meta = email.message_from_bytes(z.read(meta_name))
    requires = meta.get_all("Requires-Dist") or []
    core = [r for r in requires if "extra ==" not in r]
    assert core
    for name in OPTIONAL:
        assert not [r for r in core if r.lower().startswith(name)], (name, core)
    extras = set(meta.get_all("Provides-Extra") or [])
    assert {"perception", "sweep", "twin", "all", "test"} <= extras


def test_suites_resolve_from_the_package_in_any_folder(tmp_path: Path) -> None:
    code = ("from vservo.suites import suite_files; from vservo.resources import problems_dir, bundled_specs; "
            "print(len(suite_files('seed')), problems_dir().is_dir(), sorted(bundled_specs()))")
    env_free = {k: v for k, v in __import__("os").environ.items() if k != "VSERVO_PROBLEMS"}
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60,
                         env=env_free, check=True)
    assert out.stdout.split()[:2] == ["3", "True"]
    assert "retreat-vs-gain" in out.stdout
