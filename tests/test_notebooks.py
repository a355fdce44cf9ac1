"""The research notebooks execute from top to bottom on tiny settings (FAPCLONE_NB_SMALL=1), with
the kernel started in `notebooks/` as `jupyter lab notebooks/` does, and find the shared data from
the package's location (`tracker.data_paths`), not from the current folder."""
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


def test_notebooks_name_no_relative_data_paths():
    """`../shared` in a code cell resolves from the kernel's folder: the notebooks use shared_data()."""
    for p in NOTEBOOKS:
        nb = nbformat.read(p, as_version=4)
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert "../shared" not in cell.source and "..\\shared" not in cell.source, p.name


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, monkeypatch):
    monkeypatch.setenv("FAPCLONE_NB_SMALL", "1")
    monkeypatch.delenv("MPLBACKEND", raising=False)   # the kernel draws inline
    # what a user has: no FAPCLONE_LANDMARKER (conftest sets one for the tests) nor FAPCLONE_SHARED_DATA
    monkeypatch.delenv("FAPCLONE_LANDMARKER", raising=False)
    monkeypatch.delenv("FAPCLONE_SHARED_DATA", raising=False)
    monkeypatch.setenv("PYTHONPATH", str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    nb = nbformat.read(path, as_version=4)
    # the kernel starts in notebooks/, as `jupyter lab notebooks/` starts it
    NotebookClient(nb, timeout=300, kernel_name="python3",
                   resources={"metadata": {"path": str(ROOT / "notebooks")}}).execute()
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.get("output_type") in ("display_data", "execute_result") and "image/png" in o.get("data", {})]
    assert images, f"{path.name} drew nothing"


# ----------------------------------------------------------------- tracker.data_paths
def test_shared_data_is_found_from_the_package_not_the_current_folder(monkeypatch, tmp_path, shared_data):
    from tracker import data_paths
    monkeypatch.delenv("FAPCLONE_SHARED_DATA", raising=False)
    monkeypatch.chdir(tmp_path)                       # anywhere: here ../shared/data does not exist
    assert data_paths.project_root() == ROOT
    assert data_paths.shared_data_root() == shared_data
    clip = data_paths.shared_data("grid", "pwij3p.mpg")
    assert clip.is_absolute() and clip.is_file() and clip == shared_data / "grid" / "pwij3p.mpg"


def test_shared_data_env_overrides(monkeypatch, tmp_path):
    from render.errors import FapcloneError
    from tracker import data_paths
    (tmp_path / "mine" / "grid").mkdir(parents=True)
    (tmp_path / "mine" / "grid" / "x.mpg").write_bytes(b"")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("FAPCLONE_SHARED_DATA", "mine")          # relative: to the current folder
    assert data_paths.shared_data("grid", "x.mpg") == tmp_path / "mine" / "grid" / "x.mpg"
    with pytest.raises(FapcloneError, match=r"shared data not found: .*grid/y.mpg .*\$FAPCLONE_SHARED_DATA"):
        data_paths.shared_data("grid", "y.mpg")
    assert data_paths.shared_data("grid", "y.mpg", check=False) == tmp_path / "mine" / "grid" / "y.mpg"
    monkeypatch.setenv("FAPCLONE_SHARED_DATA", str(tmp_path / "nowhere"))
    with pytest.raises(FapcloneError, match="set \\$FAPCLONE_SHARED_DATA"):
        data_paths.shared_data("models", "face_landmarker.task")
