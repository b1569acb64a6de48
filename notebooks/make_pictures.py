"""Execute every notebook in place (outputs kept, so they show their figures when opened) and save each figure
as notebooks/pictures/<notebook>_<n>.png for the README:

    python notebooks/make_pictures.py            # all notebooks
    python notebooks/make_pictures.py budget_sweep eviction_masks
"""

from __future__ import annotations

import base64
import os
import sys
from pathlib import Path

import nbclient
import nbformat

HERE = Path(__file__).resolve().parent
PICTURES = HERE / "pictures"
INLINE_BACKEND = "module://matplotlib_inline.backend_inline"   # figures become image/png outputs


def execute(path: Path):
    notebook = nbformat.read(path, as_version=4)
    os.environ["MPLBACKEND"] = INLINE_BACKEND
    nbclient.NotebookClient(notebook, timeout=1200, kernel_name="python3",
                            resources={"metadata": {"path": str(HERE)}}).execute()
    return notebook


def figures(notebook) -> list[bytes]:
    return [base64.b64decode(output["data"]["image/png"]) for cell in notebook.cells if cell.cell_type == "code"
            for output in cell.get("outputs", []) if "image/png" in output.get("data", {})]


def main(names: list[str]) -> None:
    paths = [HERE / f"{name}.ipynb" for name in names] if names else sorted(HERE.glob("*.ipynb"))
    PICTURES.mkdir(exist_ok=True)
    for path in paths:
        notebook = execute(path)
        nbformat.write(notebook, path)
        for old in PICTURES.glob(f"{path.stem}_*.png"):
            old.unlink()
        for index, png in enumerate(figures(notebook)):
            (PICTURES / f"{path.stem}_{index}.png").write_bytes(png)
        print(f"{path.name}: executed, {len(figures(notebook))} figures -> {PICTURES}")


if __name__ == "__main__":
    main(sys.argv[1:])
