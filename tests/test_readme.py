"""The README's Python examples run as written."""

from __future__ import annotations

import os
import re

import pytest

from conftest import ROOT

BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


def test_readme_has_examples() -> None:
    assert len(BLOCKS) >= 2


@pytest.mark.slow
def test_readme_examples_run(capsys: pytest.CaptureFixture[str]) -> None:
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        namespace: dict = {}
        for block in BLOCKS:  # later blocks reuse names from earlier ones, as a reader would
            exec(compile(block, "README.md", "exec"), namespace)
    finally:
        os.chdir(cwd)
    out = capsys.readouterr().out
    assert "ibvs" in out and "partitioned" in out and "pbvs" in out
    assert namespace["qdot"].shape == (namespace["problem"].robot.nv,)
