"""The research notebooks execute from top to bottom on tiny settings (FAPCLONE_NB_SMALL=1)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

import nbformat  # noqa: E402  (test extra: nbclient, nbformat, ipykernel)
from nbclient import NotebookClient  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def test_notebooks_present_without_outputs():
    assert [p.name for p in NOTEBOOKS] == ["01_model.ipynb", "02_tracking.ipynb", "03_rate_distortion.ipynb",
                                           "04_cross_clone.ipynb", "05_real_video.ipynb"]
    for p in NOTEBOOKS:
        nb = nbformat.read(p, as_version=4)
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert not cell.outputs and cell.execution_count is None, f"{p.name}: committed outputs"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, monkeypatch):
    monkeypatch.setenv("FAPCLONE_NB_SMALL", "1")
    monkeypatch.delenv("MPLBACKEND", raising=False)   # the kernel draws inline
    monkeypatch.setenv("PYTHONPATH", str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}).execute()
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.get("output_type") in ("display_data", "execute_result") and "image/png" in o.get("data", {})]
    assert images, f"{path.name} drew nothing"
