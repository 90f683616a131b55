"""Scene files: TOML in SI units, validated into a `Scene`, built into (State, Params, Config).

- `jpbf.scene.schema`: every key, its type, default and meaning (`TABLES`; the table in
  docs/scenes.md is tested against it), validation, overrides, TOML out;
- `jpbf.scene.loading`: built-in scenes and files, parsing, `load`;
- `jpbf.scene.build`: the lattice, meshes, masses, groups and events made into arrays;
- `jpbf.scene.meshes`: triangle meshes (trimesh) to lattice particles by winding number.
"""

from jpbf.errors import SceneError
from jpbf.scene.build import Built, akinci_volumes, build, lattice_box
from jpbf.scene.loading import builtin_names, builtin_text, load, parse, read_text
from jpbf.scene.schema import (
    BOX_LISTS,
    MAX_PARTICLES,
    TABLES,
    Key,
    Scene,
    apply_overrides,
    check_resolution,
    dump_toml,
    parse_value,
    thin_walls,
    unresolved,
    validate,
)

__all__ = [
    "BOX_LISTS",
    "MAX_PARTICLES",
    "TABLES",
    "Built",
    "Key",
    "Scene",
    "SceneError",
    "akinci_volumes",
    "apply_overrides",
    "build",
    "builtin_names",
    "builtin_text",
    "check_resolution",
    "dump_toml",
    "lattice_box",
    "load",
    "parse",
    "parse_value",
    "read_text",
    "thin_walls",
    "unresolved",
    "validate",
]
