"""The API reference (mkdocs + mkdocstrings, from the docstrings) builds with --strict, so a
docstring, cross-reference or module list that breaks it fails the tests."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("mkdocs")
pytest.importorskip("mkdocstrings")

ROOT = Path(__file__).resolve().parents[1]


def test_docs_build_strict(tmp_path):
    site = tmp_path / "site"
    done = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    api = (site / "api" / "index.html").read_text()
    # Every module listed in docs/api.md got a section, and the main entry points are there.
    modules = re.findall(r"^::: (\S+)", (ROOT / "docs" / "api.md").read_text(), flags=re.M)
    assert len(modules) > 10
    for name in [
        *modules,
        "jpbf.rollout.Simulator",
        "jpbf.fit.fit",
        "jpbf.fit.shooting_loss",
        "jpbf.sweep.sweep",
        "jpbf.io.Trajectory",
        "jpbf.scene.load",
    ]:
        assert f'id="{name}"' in api, name
