"""The worked example in notebooks/ runs end to end on small data, and is stored without outputs."""

import json
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_there_is_a_worked_example():
    assert [p.name for p in NOTEBOOKS] == ["worked_example.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_stored_without_outputs(path):
    nb = json.loads(path.read_text())
    for i, cell in enumerate(nb["cells"]):
        if cell["cell_type"] == "code":
            assert cell.get("outputs") == [], f"cell {i} has outputs: strip them (jupyter nbconvert --clear-output)"
            assert cell.get("execution_count") is None, f"cell {i} has an execution count"
    assert "widgets" not in nb.get("metadata", {})


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs_end_to_end(path, tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("WORKED_EXAMPLE_DIR", str(tmp_path))
    monkeypatch.setenv("WORKED_EXAMPLE_SIZE", "16")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()   # raises CellExecutionError, with the cell and its traceback, if any cell fails
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) == 6, "the four evaluation figures, the trade plot and the rendering"
    for name in ("spectrum.png", "error_vs_rank.png", "texel_error.png", "direction_error.png"):
        assert (tmp_path / "plots" / name).stat().st_size > 0
    assert (tmp_path / "trade.png").stat().st_size > 0
    assert (tmp_path / "render.png").stat().st_size > 0
    text = "".join(o.get("text", "") for o in outputs)
    assert "met: True" in text
