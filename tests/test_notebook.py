"""The parameter-sweep notebook runs top to bottom on a real kernel (small grid)."""
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOK = ROOT / "notebooks" / "parameter_sweep.ipynb"
#: What the notebook writes, all into its output folder.
ARTEFACTS = ("sweep.csv", "fig11.png", "tuned.toml", "tuned_generated", "tuned_vs_paper.png")


def test_notebook_is_committed_without_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None


def _run(nb, cwd: Path) -> str:
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(cwd)}})
    client.execute()
    return "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)


def test_notebook_executes(tmp_path, monkeypatch):
    """Everything lands in $FJM_NOTEBOOK_OUT; the working directory stays empty."""
    work, out = tmp_path / "work", tmp_path / "artefacts"
    work.mkdir()
    monkeypatch.setenv("FJM_SWEEP_GRID", "small")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("FJM_NOTEBOOK_OUT", str(out))
    text = _run(nbformat.read(NOTEBOOK, as_version=4), work)
    assert "25 runs, verdicts {'ok': " in text and "'diverged': 0}" in text
    assert "tuned: ok; k=" in text and "configured: ok; k=5 C1=-20" in text  # each line opens with its verdict
    assert "PASS ellipse" in text
    assert f"artefacts go to {out.resolve()}" in text
    for name in ("fig11.png", "tuned_vs_paper.png", "sweep.csv", "tuned.toml"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "tuned_generated" / "ellipse" / "fjm_ellipse.c").exists()
    assert sorted(p.name for p in out.iterdir()) == sorted(ARTEFACTS)
    assert list(work.iterdir()) == []


def test_notebook_output_folder_defaults_to_out(tmp_path, monkeypatch):
    """Without $FJM_NOTEBOOK_OUT the folder is out/ under the working directory (notebooks/out/ in Jupyter)."""
    monkeypatch.delenv("FJM_NOTEBOOK_OUT", raising=False)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    first = next(c for c in nb.cells if c.cell_type == "code")
    nb.cells = [first]  # the set-up cell only: imports and the output folder
    text = _run(nb, tmp_path)
    assert f"artefacts go to {(tmp_path / 'out').resolve()}" in text
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_output_folder_is_ignored_by_git():
    lines = (ROOT / ".gitignore").read_text().splitlines()
    assert "/notebooks/out/" in lines
