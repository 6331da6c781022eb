"""notebooks/analysis.ipynb executes end to end on a tiny sweep it runs itself."""

from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "analysis.ipynb"


@pytest.mark.slow
def test_analysis_notebook_runs(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("RUSS_SIM_SWEEP_DIR", "")  # the notebook runs its own tiny sweep
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "commit the notebook without outputs"
    # kernel: ipykernel's native 'python3' spec, i.e. this interpreter (no kernelspec install needed)
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "3 finished episodes of 'icp-convergence'" in text
    assert sum("image/png" in o.get("data", {}) for o in outputs) >= 1  # the convergence plot
    assert any("text/markdown" in o.get("data", {}) and "ICP" in o["data"]["text/markdown"] for o in outputs)
