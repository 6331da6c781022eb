"""The notebooks in notebooks/ run from top to bottom on tiny settings and draw their figures.

Each notebook is executed with nbclient in a kernel of *this* interpreter (a kernelspec
written to a temporary directory, pointing at sys.executable), so it runs on a fresh
machine after `pip install -e .[test]` without `jupyter kernelspec install`, and never in
some other Python a user-level "python3" kernelspec may point to.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"

# name → (environment for the kernel: the notebook's tiny switch, minimum number of figures)
NOTEBOOKS = {
    "quickstart.ipynb": ({"RUSS_SIM_NOTEBOOK_TINY": "1"}, 3),
    # empty RUSS_SIM_SWEEP_DIR: the notebook runs its own tiny icp-convergence sweep first
    "analysis.ipynb": ({"RUSS_SIM_SWEEP_DIR": ""}, 1),
}
TIMEOUT_S = 600  # per cell; the whole tiny quickstart takes ~1 min on 2 loaded cores


def _kernel_manager(tmp_path: Path):
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager

    spec_dir = tmp_path / "kernels" / "russ_sim_test"
    spec_dir.mkdir(parents=True)
    (spec_dir / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": f"Python ({sys.executable})", "language": "python"}))
    ksm = KernelSpecManager(kernel_dirs=[str(tmp_path / "kernels")], ensure_native_kernel=False)
    return KernelManager(kernel_name="russ_sim_test", kernel_spec_manager=ksm)


def _figures(nb) -> int:
    return sum(1 for cell in nb.cells if cell.cell_type == "code" for out in cell.get("outputs", [])
               if out.get("output_type") in ("display_data", "execute_result") and "image/png" in out.get("data", {}))


def test_notebooks_are_committed_without_outputs():
    for name in NOTEBOOKS:
        nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
        dirty = [i for i, c in enumerate(nb.cells) if c.cell_type == "code" and (c.outputs or c.execution_count)]
        assert not dirty, f"{name}: cells {dirty} carry outputs; clear them before committing"


@pytest.mark.parametrize("name", sorted(NOTEBOOKS))
def test_notebook_runs(name, tmp_path, monkeypatch):
    env, min_figures = NOTEBOOKS[name]
    for k, v in {"MUJOCO_GL": "egl", **env}.items():  # the kernel inherits this environment
        monkeypatch.setenv(k, v)
    nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
    client = nbclient.NotebookClient(nb, km=_kernel_manager(tmp_path), timeout=TIMEOUT_S, allow_errors=False,
                                     resources={"metadata": {"path": str(NOTEBOOK_DIR)}})
    t0 = time.perf_counter()
    client.execute()  # raises CellExecutionError (with the traceback) if a cell fails
    wall = time.perf_counter() - t0
    errors = [out for c in nb.cells if c.cell_type == "code" for out in c.outputs if out.output_type == "error"]
    assert not errors, errors
    assert all(c.execution_count for c in nb.cells if c.cell_type == "code"), "a code cell did not run"
    n = _figures(nb)
    assert n >= min_figures, f"{name} drew {n} figures, expected at least {min_figures}"
    print(f"{name}: ran in {wall:.1f} s, {n} figures")
