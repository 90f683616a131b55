"""Reading scenes: built-in names and files, TOML parsing, overrides, validation."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from jpbf.errors import SceneError
from jpbf.scene.schema import Scene, _hint, apply_overrides, validate


def builtin_names() -> list[str]:
    return sorted(
        p.name[:-5] for p in resources.files("jpbf.scenes").iterdir() if p.name.endswith(".toml")
    )


def builtin_text(name: str) -> str:
    if name not in builtin_names():
        raise SceneError(
            f"no built-in scene '{name}'{_hint(name, builtin_names())}; see `jpbf scenes`"
        )
    return resources.files("jpbf.scenes").joinpath(f"{name}.toml").read_text()


def read_text(source: str) -> tuple[str, str]:
    """(scene name, TOML text) of a built-in name or a file path."""
    path = Path(source)
    if path.suffix == ".toml" or path.exists() or "/" in source:
        if path.is_dir():
            raise SceneError(f"scene file '{source}' is a directory")
        if not path.is_file():
            raise SceneError(f"scene file '{source}' not found")
        try:
            return path.stem, path.read_text()
        except (OSError, UnicodeDecodeError) as err:
            raise SceneError(f"cannot read scene file '{source}': {err}") from None
    return source, builtin_text(source)


def parse(text: str, origin: str = "scene") -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SceneError(f"{origin}: malformed TOML: {err}") from None


def load(source: str, overrides: dict[str, Any] | None = None) -> Scene:
    """Read, override and validate a built-in scene or a TOML file."""
    name, text = read_text(source)
    raw = parse(text, source)
    if overrides:
        raw = apply_overrides(raw, overrides)
    scene = validate(raw)
    if not scene.data["name"]:
        scene.data["name"] = name
    if Path(source).is_file():  # mesh files are relative to the scene file's folder
        for entry in scene.data.get("mesh", []):
            candidate = Path(source).parent / entry["file"]
            if not Path(entry["file"]).is_absolute() and candidate.is_file():
                entry["file"] = str(candidate.resolve())
    return scene
