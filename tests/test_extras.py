"""A feature whose optional extra is missing exits 2 with the install line to run (issue: extras).

Each case hides the module from the import system (``sys.modules[name] = None`` makes importing it
raise ModuleNotFoundError, as on a machine without it) and runs the command line.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from vservo.cli import main
from vservo.errors import MissingExtra, require_extra

ROOT = Path(__file__).resolve().parents[1]
SEED = ROOT / "problems" / "seed" / "rotz-90.toml"


def _missing(monkeypatch: pytest.MonkeyPatch, *modules: str) -> None:
    for name in modules:
        monkeypatch.setitem(sys.modules, name, None)


def test_require_extra_names_the_extra_and_only_for_a_missing_module(monkeypatch: pytest.MonkeyPatch) -> None:
    _missing(monkeypatch, "cv2")
    with pytest.raises(MissingExtra, match=r"the 'cv2' package.*pip install 'vservo\[perception\]'"):
        require_extra("cv2", "perception", "rendering")
    assert require_extra("json", "core", "anything").dumps([1]) == "[1]"


@pytest.mark.parametrize(("args", "missing", "extra"), [
    (["run", str(ROOT / "problems" / "perception" / "rotz-90-rendered.toml"), "-c", "ibvs"], ("cv2",),
     "perception"),
    (["run", str(SEED), "-c", "ibvs", "--perception", "rendered"], ("numba",), "perception"),
    (["run", str(ROOT / "problems" / "twin" / "ur5-approach.toml"), "-c", "ibvs"], ("mujoco",), "twin"),
    (["bench", "--perception", "--steps", "1"], ("cv2",), "perception"),
])
def test_the_command_exits_2_with_the_install_line(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
                                                   args: list[str], missing: tuple[str, ...], extra: str) -> None:
    _missing(monkeypatch, *missing)
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"pip install 'vservo[{extra}]'" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_dask_without_the_sweep_extra(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(f'[sweep]\nproblems = ["{SEED.as_posix()}"]\ncontrollers = ["ibvs"]\n')
    _missing(monkeypatch, "distributed", "dask")
    code = main(["sweep", "run", str(spec), "--out", str(tmp_path / "r.sqlite"), "--executor", "dask",
                 "--no-progress"])
    assert code == 2
    assert "pip install 'vservo[sweep]'" in capsys.readouterr().err


def test_parquet_export_without_pyarrow(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(f'[sweep]\nproblems = ["{SEED.as_posix()}"]\ncontrollers = ["ibvs"]\n')
    db = tmp_path / "r.sqlite"
    assert main(["sweep", "run", str(spec), "--out", str(db), "--no-progress"]) == 0
    _missing(monkeypatch, "pyarrow")
    assert main(["sweep", "export", str(db), "-o", str(tmp_path / "r.parquet"), "--format", "parquet"]) == 2
    assert "pip install 'vservo[sweep]'" in capsys.readouterr().err
