"""The quickstart notebook runs from top to bottom as a new user would run it (slow: about
3 minutes, most of it compiling): every cell without an error, the learning curve, the
rendered episode and the numpy policy's actions in its outputs."""

from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "examples" / "quickstart.ipynb"


@pytest.mark.slow
def test_the_quickstart_notebook_runs_and_shows_each_step(tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    ).execute()  # raises CellExecutionError naming the cell that failed

    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs]
    text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    shown = [kind for o in outputs for kind in o.get("data", {})]
    assert shown.count("image/png") >= 2 and "image/gif" in shown  # curves, metrics plot, episode
    assert "compiled in" in text and "episode_return" in text and "-> actions per env" in text
    (run,) = (tmp_path / "runs").iterdir()
    assert (run / "summary.json").exists() and (run / "policy" / "forward.py").exists()
    assert len(list((run / "eval").glob("*.json"))) == 2
