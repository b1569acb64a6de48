"""Every notebook in notebooks/ runs top to bottom (nbclient, a python3 kernel of this very interpreter).

New notebooks are picked up automatically. Skipped when nbclient, nbformat or ipykernel is not installed.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
CELL_TIMEOUT_S = 600


@pytest.fixture
def this_python_kernel(tmp_path, monkeypatch):
    """A "python3" kernelspec that runs sys.executable (found before any other through JUPYTER_PATH), with the
    repository importable even when the project is not installed."""
    spec_dir = tmp_path / "jupyter" / "kernels" / "python3"
    spec_dir.mkdir(parents=True)
    spec = {"argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
            "display_name": "Python 3 (tests)", "language": "python"}
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    monkeypatch.setenv("JUPYTER_PATH", os.pathsep.join(filter(None, [str(tmp_path / "jupyter"),
                                                                    os.environ.get("JUPYTER_PATH")])))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    # The inline backend renders headless and turns each figure into an image/png output (Agg would show none).
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    return "python3"


def plots(source: str) -> bool:
    return any(call in source for call in ("plt.show()", "plt.subplots(", "plt.figure("))


# The heavier notebooks (a trained-weights claim run, a budget sweep) run with -m slow.
HEAVY_NOTEBOOKS = ("claim.ipynb", "budget_sweep.ipynb")


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.name in HEAVY_NOTEBOOKS else p
                                  for p in NOTEBOOKS], ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, this_python_kernel):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    notebook = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(notebook, timeout=CELL_TIMEOUT_S, kernel_name=this_python_kernel,
                                     resources={"metadata": {"path": str(path.parent)}})
    client.execute()  # raises CellExecutionError naming the failing cell and its traceback
    for index, cell in enumerate(notebook.cells):
        if cell.cell_type == "code" and plots(cell.source):
            kinds = [kind for output in cell.outputs for kind in output.get("data", {})]
            assert "image/png" in kinds, f"{path.name} cell {index} plots but shows no figure: {kinds}"


# The heavier notebooks (a trained-weights claim run, a budget sweep) run with -m slow.
HEAVY_NOTEBOOKS = ("claim.ipynb", "budget_sweep.ipynb")


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.name in HEAVY_NOTEBOOKS else p
                                  for p in NOTEBOOKS], ids=[p.name for p in NOTEBOOKS])
def test_notebook_is_committed_with_its_figures(path):
    """Opened on GitHub or in Jupyter, a notebook shows its figures without being run (make_pictures.py)."""
    nbformat = pytest.importorskip("nbformat")
    notebook = nbformat.read(path, as_version=4)
    for index, cell in enumerate(notebook.cells):
        if cell.cell_type == "code" and plots(cell.source):
            assert any("image/png" in output.get("data", {}) for output in cell.outputs), \
                f"{path.name} cell {index}: run python notebooks/make_pictures.py and commit the notebook"
