"""The tutorials (notebooks/*.ipynb) run from top to bottom on a fresh kernel, as a reader runs
them; a failing cell stops the test with the notebook, the cell's number and its source."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
ARTIFACTS = Path(__file__).resolve().parents[1] / "out" / "test-artifacts" / "notebooks"


def test_there_is_a_tutorial_for_each_topic():
    assert len(NOTEBOOKS) == 7, [p.name for p in NOTEBOOKS]


@pytest.fixture(scope="module")
def kernel(tmp_path_factory):
    """A ``python3`` kernel of this interpreter, found before any other of that name (a user's
    or the system's would run the notebooks outside this environment)."""
    jupyter = tmp_path_factory.mktemp("jupyter")
    spec = jupyter / "kernels" / "python3"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (this environment)", "language": "python"}))
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("JUPYTER_PATH", str(jupyter))
        yield "python3"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_the_notebook_runs_from_top_to_bottom(path, tmp_path, kernel):
    book = nbformat.read(path, as_version=4)
    client = NotebookClient(book, timeout=300, kernel_name=kernel, resources={"metadata": {"path": str(tmp_path)}})
    try:
        client.execute()
    except CellExecutionError as e:
        ran = [i for i, c in enumerate(book.cells) if c.cell_type == "code" and c.get("execution_count")]
        where = ran[-1] if ran else "?"
        pytest.fail(f"{path.name}: cell {where} failed:\n{book.cells[where].source if ran else ''}\n\n{e}")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    nbformat.write(book, ARTIFACTS / path.name)  # with its outputs, to look at
    figures = sum(1 for c in book.cells if c.cell_type == "code" for o in c.get("outputs", [])
                  if "image/png" in o.get("data", {}))
    assert figures >= 1, f"{path.name} draws no figure"
