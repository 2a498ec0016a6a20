"""The example notebook runs top to bottom (nbclient) and matches its jupytext source."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "examples" / "visual_servoing.ipynb"


def test_notebook_matches_its_percent_script():
    jupytext = pytest.importorskip("jupytext")
    script = jupytext.read(ROOT / "examples" / "visual_servoing.py")
    nb = jupytext.read(NOTEBOOK)
    assert [c.source for c in script.cells] == [c.source for c in nb.cells]


@pytest.mark.slow
def test_notebook_executes(tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    env_path = os.environ.get("PYTHONPATH", "")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT / "src"), env_path) if p)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                         resources={"metadata": {"path": str(ROOT / "examples")}})
        client.execute()
    finally:
        os.environ["PYTHONPATH"] = env_path
    outputs = {i: c.get("outputs", []) for i, c in enumerate(nb.cells) if c.cell_type == "code"}
    kinds = [o.get("output_type") for outs in outputs.values() for o in outs]
    assert "error" not in kinds
    html = [o["data"]["text/html"] for outs in outputs.values() for o in outs
            if o.get("output_type") == "execute_result" and "text/html" in o.get("data", {})]
    assert any("<b>Problem</b> panda-rotz" in h for h in html)  # Problem._repr_html_
    assert any("<b>Trajectory</b> rotz-90 / partitioned" in h for h in html)  # Trajectory._repr_html_
    images = [o for outs in outputs.values() for o in outs if "image/png" in o.get("data", {})]
    assert images, "the figure was not displayed inline"
    texts = " ".join(str(o.get("text", "")) for outs in outputs.values() for o in outs)
    assert "final error" in texts
