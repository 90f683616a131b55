"""Every notebook in notebooks/ runs top to bottom at the small size (JPBF_NOTEBOOK_SMALL=1).

The notebooks assert their own key results (a fit recovers its hidden values, the dam-break
front is near the experiment, ...), so a wrong number fails here as well as an exception. Each
runs in its own temporary directory, so nothing is written into the repository.

The kernel is this interpreter (`sys.executable`), from a kernel spec written to a temporary
directory, so a fresh `.venv` needs no `ipykernel install`. The selected notebooks run two at a
time in separate kernels (the machine's cores are the limit: most of the time is XLA
compilation, one core per kernel).
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import sys
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

# Under pytest-xdist the module's tests stay on one worker: its fixture runs them all at once.
pytestmark = pytest.mark.xdist_group("notebooks")

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
KERNEL = "jpbf-test-python"
PARALLEL = int(os.environ.get("JPBF_NOTEBOOK_JOBS", "2"))
CELL_TIMEOUT = 600


def _kernel_spec(root: Path) -> Path:
    spec = root / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(
        json.dumps(
            {
                "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
                "display_name": "jpbf test kernel",
                "language": "python",
            }
        )
    )
    return root


async def _run_all(paths, workdir: Path, env: dict) -> dict:
    """Execute each notebook; returns name -> (seconds, exception or None)."""
    limit = asyncio.Semaphore(PARALLEL)
    results = {}

    async def one(path: Path):
        async with limit:
            nb = nbformat.read(path, as_version=4)
            cwd = workdir / path.stem
            cwd.mkdir()
            client = nbclient.NotebookClient(
                nb,
                kernel_name=KERNEL,
                timeout=CELL_TIMEOUT,
                resources={"metadata": {"path": str(cwd)}},
            )
            t0 = time.perf_counter()
            try:
                await client.async_execute(env=env)
                error = None
            except Exception as err:  # noqa: BLE001 - reported by the notebook's own test
                error = err
            results[path.stem] = (time.perf_counter() - t0, error)

    await asyncio.gather(*(one(p) for p in paths))
    return results


@pytest.fixture(scope="module")
def executed(request, tmp_path_factory):
    """Run the notebooks selected in this session (all, or those picked with -k) once."""
    selected = {
        item.callspec.params["path"].stem
        for item in request.session.items
        if item.module.__name__ == __name__
        and hasattr(item, "callspec")
        and "path" in item.callspec.params
    }
    paths = [p for p in NOTEBOOKS if p.stem in selected] or NOTEBOOKS
    # Longest first, so the last one to start is a short one (measured order, small size).
    paths.sort(key=lambda p: {"02": 0, "04": 1, "03": 2}.get(p.stem[:2], 3))
    root = tmp_path_factory.mktemp("notebooks")
    env = dict(os.environ)
    env["JPBF_NOTEBOOK_SMALL"] = "1"
    env["JUPYTER_PATH"] = os.pathsep.join(
        [str(_kernel_spec(root / "jupyter")), env.get("JUPYTER_PATH", "")]
    )
    # One plain device, whatever the session set; compiler options (make test's) are kept.
    flags = [f for f in env.pop("XLA_FLAGS", "").split() if "device_count" not in f]
    if flags:
        env["XLA_FLAGS"] = " ".join(flags)
    old = os.environ.get("JUPYTER_PATH")
    os.environ["JUPYTER_PATH"] = env["JUPYTER_PATH"]  # where this process finds the kernel spec
    try:
        work = root / "work"
        work.mkdir()
        results = asyncio.run(_run_all(paths, work, env))
    finally:
        if old is None:
            os.environ.pop("JUPYTER_PATH", None)
        else:
            os.environ["JUPYTER_PATH"] = old
    for name, (seconds, error) in sorted(results.items()):
        print(f"{name}: {seconds:.1f} s{'' if error is None else ' FAILED'}")
    return results


def test_notebooks_exist():
    names = {p.stem for p in NOTEBOOKS}
    for prefix in (
        "01_quickstart",
        "02_parameter_identification",
        "03_sweeps_and_tradeoffs",
        "04_containers",
        "05_validation",
    ):
        assert prefix in names


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_outputs_stripped(path):
    """Notebooks are committed without outputs (they would be stale and bloat the history)."""
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None, (
                f"{path.name}: strip the outputs"
            )


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, executed):
    seconds, error = executed[path.stem]
    plain = re.sub(r"\x1b\[[0-9;]*m", "", str(error))  # the kernel's traceback, without colours
    assert error is None, f"{path.name} failed after {seconds:.0f} s:\n{plain}"
