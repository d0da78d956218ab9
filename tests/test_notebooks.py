"""The notebooks run top to bottom on the CPU (nbclient, a fresh kernel each, tiny configuration)."""

import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def run_notebook(name: str, tmp_path: Path, monkeypatch) -> float:
    # The kernel inherits this process's environment, so XLA_FLAGS as conftest.py left it: the CPU-safe
    # flags and the fast compiles (the tiny runs are all compile: the quickstart's programs compiled
    # cold in 124 s instead of 189 s on 2 cores, same numbers), unless OMEGA_TEST_FULL_OPT=1.
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    monkeypatch.setenv("OMEGA_QUICKSTART_OUT", str(tmp_path / "quickstart"))
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    t0 = time.perf_counter()
    client.execute()  # raises CellExecutionError (with the traceback) if a cell fails
    elapsed = time.perf_counter() - t0
    print(f"\n[{name}] executed in {elapsed:.1f} s")
    return elapsed


def test_kinematics_notebook(tmp_path, monkeypatch):
    run_notebook("kinematics.ipynb", tmp_path, monkeypatch)


def test_quickstart_notebook(tmp_path, monkeypatch):
    run_notebook("quickstart.ipynb", tmp_path, monkeypatch)
    assert (tmp_path / "quickstart" / "train" / "checkpoints").is_dir()
    assert (tmp_path / "quickstart" / "deploy" / "policy.onnx").is_file()
    # the video cell renders wherever a GL backend works (OSMesa on this CPU, if installed)
    import os
    import subprocess
    import sys

    probe = subprocess.run([sys.executable, "-c", "from omega.viz import gl_available; import sys; sys.exit(1 if gl_available() else 0)"],
                           env=dict(os.environ, MUJOCO_GL="osmesa"), capture_output=True)
    if probe.returncode == 0:
        gif = tmp_path / "quickstart" / "rollout.gif"
        assert gif.is_file() and gif.stat().st_size > 1000


@pytest.mark.parametrize("name", ["quickstart.ipynb", "kinematics.ipynb"])
def test_notebooks_are_committed_without_outputs(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code")
