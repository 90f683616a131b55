"""Named solver presets, derived from the speed–accuracy measurement, not guessed.

`experiments/tradeoff.py --write-presets` measures the 2D dam break over iterations × dt and
writes `presets.json` beside this file: for each name, the cheapest setting (wall time per
simulated second) that meets that preset's accuracy targets, with the figures it measured.
`jpbf run SCENE --preset NAME` applies a preset's scene keys before any `--set`.
"""

from __future__ import annotations

import json
from importlib import resources

from jpbf.scene import SceneError


def presets() -> dict:
    """name -> {"keys": {scene key: value}, "targets": ..., "measured": ...}."""
    return json.loads(resources.files("jpbf").joinpath("presets.json").read_text())


def preset_overrides(name: str) -> dict:
    """The scene keys of preset `name`, or a one-line SceneError naming the presets."""
    known = presets()
    if name not in known:
        raise SceneError(f"unknown preset '{name}'; choose one of {', '.join(known)}")
    return dict(known[name]["keys"])
