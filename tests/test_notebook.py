"""The parameter-sweep notebook runs top to bottom on a real kernel (small grid)."""
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK = Path(__file__).resolve().parent.parent / "notebooks" / "parameter_sweep.ipynb"


def test_notebook_is_committed_without_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None


def test_notebook_executes(tmp_path, monkeypatch):
    monkeypatch.setenv("FJM_SWEEP_GRID", "small")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    text = "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "25 runs, 0 diverged" in text
    assert "tuned: k=" in text and "configured: k=5 C1=-20" in text
    assert "PASS ellipse" in text
    for name in ("fig11.png", "tuned_vs_paper.png", "sweep.csv", "tuned.toml"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert (tmp_path / "tuned_generated" / "ellipse" / "fjm_ellipse.c").exists()
