"""The code passes ruff (its configuration is in pyproject.toml: lines of at most 100)."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_code_passes_ruff():
    ruff = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    if ruff is None:
        pytest.skip("ruff is not installed (it is in the test extra)")
    done = subprocess.run(
        [ruff, "check", "--output-format", "concise", str(ROOT)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stdout[-3000:]


# JAX's internals and its semi-public transformation modules change between releases; the
# package's custom rules use jax.custom_jvp / custom_vjp / custom_vmap / jax.ffi only, all
# in jpbf/native/autodiff.py.
PRIVATE_JAX = re.compile(r"jax\._src|jax\.interpreters|jax\.core\b|jax\.extend|jaxlib\.")


def test_the_package_uses_public_jax_only():
    found = [
        f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
        for path in sorted((ROOT / "jpbf").rglob("*.py"))
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if PRIVATE_JAX.search(line)
    ]
    assert not found, "\n".join(found)


CUSTOM_RULE = re.compile(r"custom_jvp|custom_vjp|custom_vmap|\.defjvp|\.defvjp|\.def_vmap")
RULES_MODULE = ROOT / "jpbf" / "native" / "autodiff.py"


def test_every_custom_transformation_rule_lives_in_one_module():
    found = [
        f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
        for path in sorted((ROOT / "jpbf").rglob("*.py"))
        if path != RULES_MODULE
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if CUSTOM_RULE.search(line) and not line.lstrip().startswith("#")
    ]
    assert not found, "\n".join(found)
    assert CUSTOM_RULE.search(RULES_MODULE.read_text())
