"""The API reference (mkdocs + mkdocstrings, from the docstrings) builds with --strict, so a
docstring, cross-reference or module list that breaks it fails the tests."""

from __future__ import annotations

import json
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
        "jpbf.simulate.rollout.Simulator",
        "jpbf.inverse.fit.fit",
        "jpbf.inverse.fit.shooting_loss",
        "jpbf.studies.sweep.sweep",
        "jpbf.io.trajectory.Trajectory",
        "jpbf.scene.loading.load",
        "jpbf.scene.build.build",
    ]:
        assert f'id="{name}"' in api, name
    # The notebooks are rendered as tutorial pages (docs/tutorials links to notebooks/).
    for notebook in sorted((ROOT / "notebooks").glob("*.ipynb")):
        page = site / "tutorials" / notebook.stem / "index.html"
        assert page.exists(), notebook.name
        title = json.loads(notebook.read_text())["cells"][0]["source"][0].lstrip("# ").strip()
        assert title.split(":")[0] in page.read_text(), notebook.name


def test_the_scene_key_table_matches_the_schema():
    """Every key of `jpbf.scene.TABLES` has a row in docs/scenes.md; where the row is the
    key's alone and its default is a plain value, the row's default is the schema's."""
    from jpbf.scene.schema import _REQUIRED, TABLES

    rows = []
    for line in (ROOT / "docs" / "scenes.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| `") and len(cells) >= 3:
            rows.append((cells[0], cells[1]))
    prefixes = {"": [""], "box": ["[[fluid]] ", "[[static]] "]}
    for table, keys in TABLES.items():
        for name, key in keys.items():
            for prefix in prefixes.get(table, [f"[{table}] "]):
                matching = [
                    (k, d)
                    for k, d in rows
                    if k.strip("`").startswith(prefix)
                    and re.search(rf"\b{name}\b", k[len(prefix) :] if prefix else k)
                ]
                assert matching, f"no row for {prefix}{name}"
                cell = matching[0][0]
                names = re.findall(r"[a-z_]+", cell[len(prefix) + 1 :] if prefix else cell)
                plain = key.default is not _REQUIRED and isinstance(key.default, (str, int, float))
                if len(names) == 1 and plain and not isinstance(key.default, bool):
                    shown = matching[0][1].strip("`").strip('"')
                    if isinstance(key.default, str):
                        assert shown == key.default, (name, shown, key.default)
                    else:
                        assert float(shown) == float(key.default), (name, shown, key.default)


def test_the_command_line_page_shows_every_command_and_option():
    from jpbf import cli

    page = (ROOT / "docs" / "cli.md").read_text()
    parser = cli._parser()
    commands = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, sub in commands.choices.items():
        assert f"## jpbf {name}" in page, name
        for action in sub._actions:
            for option in action.option_strings:
                assert option in page, (name, option)


def _commands_in_docs():
    """Every `jpbf ...` line of a code block in the docs and the README (continuation lines
    joined), as (page, command)."""
    pages = sorted((ROOT / "docs").rglob("*.md")) + [ROOT / "README.md"]
    for page in pages:
        for block in re.findall(r"```[a-z]*\n(.*?)```", page.read_text(), re.S):
            for line in block.replace("\\\n", " ").splitlines():
                line = re.split(r"\s+#", line)[0].strip().removeprefix("$ ")
                if line.startswith("jpbf "):
                    yield page.relative_to(ROOT), line


def test_every_command_the_docs_show_parses():
    """Each command the docs tell a reader to type is one the command line accepts (its
    arguments parsed by `jpbf.cli`'s own parser; nothing runs)."""
    import shlex

    from jpbf import cli

    parser = cli._parser()
    shown = list(_commands_in_docs())
    assert len(shown) > 5
    for page, line in shown:
        words = [w for w in shlex.split(line)[1:] if w not in ("\\",)]
        if any(re.search(r"<|\.\.\.|…|[A-Z]{2,}|\|", w) for w in words):
            continue  # a template (`jpbf run SCENE --out RUN.h5`), not a command
        try:
            parser.parse_args(words)
        except (SystemExit, cli.UsageError) as error:
            pytest.fail(f"{page}: `{line}` is not a command jpbf accepts ({error})")
