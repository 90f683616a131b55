"""The scene schema: every key with its type, default and meaning (`TABLES`), validation
into a `Scene`, overrides of dotted keys, and TOML out. Validation happens once, on the host,
before anything is compiled, and every problem is a `SceneError` whose message names the key.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import tomllib
from typing import Any

import numpy as np

from jpbf.errors import SceneError
from jpbf.physics.state import (
    NEIGHBOR_BACKENDS,
    PAIR_BACKENDS,
    PARAM_DEFAULTS,
)

_REQUIRED = object()


@dataclasses.dataclass(frozen=True)
class Key:
    """One scene key: its kind, default and the checks it must pass."""

    kind: str  # "int", "float", "bool", "str", "vector"
    default: Any = None
    doc: str = ""
    positive: bool = False
    non_negative: bool = False
    choices: tuple = ()


TABLES: dict[str, dict[str, Key]] = {
    "": {
        "name": Key("str", "", "a short name for the scene"),
        "description": Key("str", "", "free text"),
        "dim": Key("int", _REQUIRED, "2 or 3", choices=(2, 3)),
        "steps": Key("int", None, "number of steps (or give `duration`)", positive=True),
        "duration": Key(
            "float", None, "simulated seconds; steps = round(duration/dt)", positive=True
        ),
    },
    "domain": {
        "min": Key("vector", _REQUIRED, "lower corner of the box particles are kept in, m"),
        "max": Key("vector", _REQUIRED, "upper corner, m"),
        "walls": Key(
            "str",
            "boundary",
            "`boundary` (the walls count in the density constraint as the rest lattice beyond "
            "them, and fluid is kept half a spacing inside) or `projection` (a clip onto the "
            "wall planes only: fluid next to a wall reads under-dense and packs onto it)",
            choices=("boundary", "projection"),
        ),
    },
    "particles": {
        "spacing": Key(
            "float", _REQUIRED, "lattice spacing of fluid and static particles, m", positive=True
        ),
        "static_mass": Key(
            "str",
            "lattice",
            "how static particles' masses are set: `lattice` (static_rest_density over the "
            "full-lattice kernel sum, like fluid: the seeded fluid sits at rest density against "
            "static particles on the lattice) or `akinci` (static_rest_density times the "
            "Akinci 2012 volume 1/Σ_k W_bk over static neighbours: heavier faces, so the seed "
            "starts compressed beside them)",
            choices=("akinci", "lattice"),
        ),
    },
    "box": {  # the keys of each [[fluid]] and [[static]] entry
        "min": Key("vector", _REQUIRED, "lower corner, m"),
        "max": Key("vector", _REQUIRED, "upper corner, m; centres at min + spacing/2 + i·spacing"),
        "name": Key("str", "", "a group name (used by later scene events)"),
    },
    "solver": {
        "dt": Key("float", PARAM_DEFAULTS["dt"], "time step, s", positive=True),
        "iterations": Key("int", 4, "density-constraint iterations per step", positive=True),
        "kernel_radius": Key(
            "float", None, "SPH support h, m (default 2 × spacing)", positive=True
        ),
        "relaxation": Key(
            "float",
            PARAM_DEFAULTS["relaxation"],
            "dimensionless ε of λ, as a fraction of a full neighbourhood's Σ|∇C|²",
            non_negative=True,
        ),
        "constraint": Key(
            "str",
            "unilateral",
            "`unilateral` (resist compression only: C = max(ρ/ρ0 − 1, 0)) or `bilateral` "
            "(the paper's C = ρ/ρ0 − 1, which also pulls an under-dense surface together)",
            choices=("unilateral", "bilateral"),
        ),
        "neighbor_backend": Key(
            "str",
            "auto",
            "`auto` (the fastest valid one: `native` on CPU where it was built, else `grid`), "
            "`native` (compiled C++ cell grid through jax.ffi, CPU only), `grid` (own sorted "
            "cell grid in JAX) or `jax_md` (jax-md's lists, the reference); all give the same "
            "neighbours",
            choices=NEIGHBOR_BACKENDS,
        ),
        "pair_backend": Key(
            "str",
            "auto",
            "how the density-constraint iterations run: `auto` (`native` on CPU where it was "
            "built, else `jax`), `native` (one compiled C++ call per step through jax.ffi, CPU "
            "only; gradients are the pure-JAX passes') or `jax`",
            choices=PAIR_BACKENDS,
        ),
        "neighbor_capacity_multiplier": Key(
            "float", 1.25, "slack of neighbour lists over what allocation measured", positive=True
        ),
        "substeps": Key(
            "int",
            1,
            "split each step into this many PBF steps of dt/substeps (against tunnelling)",
            positive=True,
        ),
        "max_speed": Key(
            "float",
            0.0,
            "largest predicted move per (sub)step, in kernel radii (0: no limit)",
            non_negative=True,
        ),
    },
    "physics": {
        "gravity": Key("vector", None, "m/s² (default −9.81 along y)"),
        "rest_density": Key(
            "float", PARAM_DEFAULTS["rest_density"], "fluid rest density ρ0, kg/m³", positive=True
        ),
        "static_rest_density": Key(
            "float",
            None,
            "rest density used for static particles' masses (default ρ0), kg/m³",
            positive=True,
        ),
        "scorr_k": Key(
            "float",
            PARAM_DEFAULTS["scorr_k"],
            "s_corr strength k, in units of h² (0 switches it off)",
            non_negative=True,
        ),
        "scorr_n": Key("float", PARAM_DEFAULTS["scorr_n"], "s_corr exponent n", positive=True),
        "scorr_dq": Key(
            "float",
            PARAM_DEFAULTS["scorr_dq"],
            "s_corr Δq as a fraction of h, in (0, 1): s_corr divides by W(Δq), which is 0 at h",
            positive=True,
        ),
        "vorticity": Key(
            "float",
            PARAM_DEFAULTS["vorticity"],
            "vorticity confinement ε, m/s (0 switches it off)",
            non_negative=True,
        ),
        "viscosity": Key(
            "float",
            PARAM_DEFAULTS["viscosity"],
            "XSPH c, dimensionless (0 switches it off)",
            non_negative=True,
        ),
        "friction": Key(
            "float",
            PARAM_DEFAULTS["friction"],
            "boundary friction of the domain's walls and implicit bodies, by `friction_law`: "
            "ν_b in m²/s (`viscous`: each takes min(1, ν_b dt/h² φ_b) of the tangential "
            "velocity relative to it per step) or C_f (`drag`: a wall shear stress ρ C_f |u| u); "
            "0 switches it off (jpbf.physics.bodies)",
            non_negative=True,
        ),
        "friction_law": Key(
            "str",
            "viscous",
            "`viscous` (a boundary viscosity ν_b) or `drag` (a wall shear stress coefficient "
            "C_f, the same stress per unit area at any spacing)",
            choices=("viscous", "drag"),
        ),
    },
    "output": {
        "save_every": Key("int", 10, "steps between saved frames", positive=True),
    },
}
BOX_LISTS = ("fluid", "static")
BOUNDARIES = ("implicit", "particles")
_BOUNDARY = Key(
    "str",
    "implicit",
    "`implicit` (a distance field: the rest lattice beyond its surface in the density, "
    "collision along its gradient; jpbf.physics.bodies) or `particles` (a shell of static "
    "particles, which events can unlock or disable)",
    choices=BOUNDARIES,
)
# A [[static]] box: a box, and how it is a boundary.
STATIC_BOX = {**TABLES["box"], "boundary": _BOUNDARY}

# Arrays of tables for meshes, events and gravity keyframes (see `jpbf.scene.meshes` and `events`).
# A resolved scene holds them only where they are given, so older scenes resolve (and store
# their TOML) exactly as before.
LISTS: dict[str, dict[str, Key]] = {
    "mesh": {
        "file": Key(
            "str",
            _REQUIRED,
            "OBJ/PLY/STL path, relative to the scene file, or a packaged mesh "
            "(`bunny.ply`, `rabbit.obj`, `wine_bottle.obj`)",
        ),
        "role": Key(
            "str",
            _REQUIRED,
            "`container` (a closed shell around the inside), `obstacle` (the solid inside), "
            "`sheet` (the surface itself, open meshes included; implicit only) or `fluid` "
            "(the inside filled)",
            choices=("container", "obstacle", "sheet", "fluid"),
        ),
        "boundary": _BOUNDARY,
        "density": Key(
            "str",
            "map",
            "how an implicit container or obstacle counts its rest lattice in the density: "
            "`map` (its density map, exact at edges and corners) or `plane` (the tangent "
            "plane's, exact on faces only); a sheet always counts its plane",
            choices=("map", "plane"),
        ),
        "map_cell": Key(
            "float",
            None,
            "node spacing of an implicit body's sampled distance field and density map, m "
            "(default half the particle spacing)",
            positive=True,
        ),
        "name": Key("str", "", "group name (default mesh0, mesh1, …)"),
        "scale": Key("float", 1.0, "uniform scale, applied first", positive=True),
        "rotation": Key(
            "vector",
            None,
            "Euler angles in degrees about the fixed x, then y, then z axes (default none)",
        ),
        "translation": Key("vector", None, "m, applied last (default none)"),
        "object": Key("str", "", "use only this object of a file with several (default: all)"),
        "split": Key(
            "bool",
            False,
            "one group per object of the file, named NAME.OBJECT (default: one group, merged)",
        ),
        "thickness": Key(
            "float",
            None,
            "shell thickness of a container, a particle obstacle's skin or a sheet, m "
            "(default the kernel radius; a sheet's 0)",
            non_negative=True,
        ),
        "clip_min": Key(
            "vector",
            None,
            "keep only particles above this corner, m (e.g. fill a container part way)",
        ),
        "clip_max": Key("vector", None, "keep only particles below this corner, m"),
    },
    "events": {
        "t": Key(
            "float",
            _REQUIRED,
            "time, s (applies from the first step starting at or after it)",
            non_negative=True,
        ),
        "action": Key(
            "str",
            _REQUIRED,
            "`unlock` (static group becomes fluid), "
            "`disable` (group leaves the physics, held in place) or `enable`",
            choices=("unlock", "enable", "disable"),
        ),
        "group": Key("str", _REQUIRED, "a group name (of a box or mesh)"),
    },
    "motion": {
        "group": Key("str", _REQUIRED, "the static group that moves (a box's or mesh's name)"),
        "pivot": Key(
            "vector",
            None,
            "the point it rotates about, m, where the group was seeded (it moves with the "
            "translation; default the seeded group's centroid)",
        ),
    },
    "gravity_keys": {
        "t": Key(
            "float", _REQUIRED, "time of the key, s (keys in increasing time)", non_negative=True
        ),
        "value": Key(
            "vector",
            _REQUIRED,
            "gravity at that time, m/s²: magnitude interpolated linearly, "
            "direction turned at a constant rate",
        ),
    },
}


# The keys of one `[[motion]]` entry (`[[motion.keys]]`).
MOTION_KEYS: dict[str, Key] = {
    "t": Key("float", _REQUIRED, "time of the key, s (keys in increasing time)", non_negative=True),
    "translation": Key(
        "vector", None, "m, from where the group was seeded (interpolated linearly; default 0)"
    ),
    "rotation": Key(
        "vector",
        None,
        "degrees about the pivot: Euler angles about the fixed x, then y, then z axes in 3D "
        "(as [[mesh]]; interpolated by slerp, along the shorter arc), one angle about z in 2D "
        "(a number or a list of one; interpolated linearly); default none",
    ),
}


def _hint(name: str, valid) -> str:
    """The nearest valid name where one is close (a misspelling), else all of them: a name
    far from every valid one is a different word, and its nearest would mislead."""
    close = difflib.get_close_matches(name, list(valid), n=1)
    if close:
        return f" (did you mean '{close[0]}'?)"
    return f" (valid: {', '.join(sorted(valid))})" if valid else ""


def _check_value(path: str, key: Key, value, dim: int | None):
    kind = key.kind
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise SceneError(f"{path} must be an integer, got {value!r}")
    elif kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SceneError(f"{path} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise SceneError(f"{path} must be finite, got {value!r}")
    elif kind == "bool":
        if not isinstance(value, bool):
            raise SceneError(f"{path} must be true or false, got {value!r}")
    elif kind == "str":
        if not isinstance(value, str):
            raise SceneError(f"{path} must be a string, got {value!r}")
    elif kind == "vector":
        if not isinstance(value, list) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
        ):
            raise SceneError(f"{path} must be a list of numbers, got {value!r}")
        if dim is not None and len(value) != dim:
            raise SceneError(f"{path} must have {dim} components (dim = {dim}), got {len(value)}")
        value = [float(v) for v in value]
        if not all(math.isfinite(v) for v in value):
            raise SceneError(f"{path} must be finite, got {value!r}")
    if key.choices and value not in key.choices:
        raise SceneError(f"{path} must be one of {', '.join(map(str, key.choices))}, got {value!r}")
    if key.positive and value <= 0:
        raise SceneError(f"{path} must be positive, got {value!r}")
    if key.non_negative and value < 0:
        raise SceneError(f"{path} must be non-negative, got {value!r}")
    return value


def _resolve_table(path: str, raw: dict, keys: dict[str, Key], dim) -> dict:
    if not isinstance(raw, dict):
        raise SceneError(f"{path or 'scene'} must be a table")
    out = {}
    for name, value in raw.items():
        if name not in keys:
            raise SceneError(f"unknown key '{path + '.' if path else ''}{name}'{_hint(name, keys)}")
        out[name] = _check_value(f"{path + '.' if path else ''}{name}", keys[name], value, dim)
    for name, key in keys.items():
        if name not in out:
            if key.default is _REQUIRED:
                raise SceneError(f"missing key '{path + '.' if path else ''}{name}'")
            out[name] = copy.deepcopy(key.default)
    return out


@dataclasses.dataclass(frozen=True)
class Scene:
    """A validated scene: every key resolved, defaults filled in.

    `data` is the resolved TOML tree; `to_toml()` writes it back (stored in trajectories).
    """

    data: dict

    @property
    def dim(self) -> int:
        return self.data["dim"]

    @property
    def steps(self) -> int:
        return self.data["steps"]

    @property
    def save_every(self) -> int:
        return self.data["output"]["save_every"]

    @property
    def dt(self) -> float:
        return self.data["solver"]["dt"]

    @property
    def kernel_radius(self) -> float:
        return self.data["solver"]["kernel_radius"]

    def to_toml(self) -> str:
        return dump_toml(self.data)

    def with_overrides(self, overrides: dict[str, Any]) -> "Scene":
        return validate(apply_overrides(unresolved(self.data), overrides))


def unresolved(data: dict) -> dict:
    """A resolved tree as raw input again (unset optional keys dropped)."""
    return _drop_none(copy.deepcopy(data))


def _drop_none(tree):
    if isinstance(tree, dict):
        return {k: _drop_none(v) for k, v in tree.items() if v is not None}
    if isinstance(tree, list):
        return [_drop_none(v) for v in tree]
    return tree


def validate(raw: dict) -> Scene:
    """Check a raw TOML tree and resolve every default. Raises `SceneError`."""
    if not isinstance(raw, dict):
        raise SceneError("a scene must be a TOML table")
    valid_top = set(TABLES[""]) | (set(TABLES) - {"", "box"}) | set(BOX_LISTS) | set(LISTS)
    for name in raw:
        if name not in valid_top:
            raise SceneError(f"unknown key '{name}'{_hint(name, valid_top)}")
    top = {k: v for k, v in raw.items() if k in TABLES[""]}
    if "dim" not in raw:
        raise SceneError("missing key 'dim'")
    dim = _check_value("dim", TABLES[""]["dim"], raw["dim"], None)
    data = _resolve_table("", top, TABLES[""], dim)
    for table in ("domain", "particles", "solver", "physics", "output"):
        data[table] = _resolve_table(table, raw.get(table, {}), TABLES[table], dim)
    for group in BOX_LISTS:
        entries = raw.get(group, [])
        if not isinstance(entries, list):
            raise SceneError(f"{group} must be an array of tables: write [[{group}]]")
        keys = STATIC_BOX if group == "static" else TABLES["box"]
        data[group] = [
            _resolve_table(f"{group}[{i}]", entry, keys, dim) for i, entry in enumerate(entries)
        ]
    for group, keys in LISTS.items():
        entries = raw.get(group, [])
        if not isinstance(entries, list):
            raise SceneError(f"{group} must be an array of tables: write [[{group}]]")
        if group == "motion":
            entries = [_resolve_motion(i, e, dim) for i, e in enumerate(entries)]
            if entries:
                data[group] = entries
        elif entries:
            data[group] = [
                _resolve_table(f"{group}[{i}]", e, keys, dim) for i, e in enumerate(entries)
            ]
    _check_lists(data, dim)

    spacing = data["particles"]["spacing"]
    solver, physics = data["solver"], data["physics"]
    if solver["kernel_radius"] is None:
        solver["kernel_radius"] = 2.0 * spacing
    if solver["kernel_radius"] <= spacing:
        raise SceneError(
            f"solver.kernel_radius ({solver['kernel_radius']}) "
            f"must exceed particles.spacing ({spacing})"
        )
    if physics["scorr_dq"] >= 1.0:
        raise SceneError(
            f"physics.scorr_dq must be below 1 (a fraction of h; s_corr divides by W(Δq), "
            f"which is 0 at h), got {physics['scorr_dq']}"
        )
    if physics["gravity"] is None:
        physics["gravity"] = [0.0, -9.81, 0.0][:dim] if dim == 3 else [0.0, -9.81]
    if physics["static_rest_density"] is None:
        physics["static_rest_density"] = physics["rest_density"]

    if data["steps"] is None and data["duration"] is None:
        raise SceneError("give either 'steps' or 'duration'")
    if data["steps"] is not None and data["duration"] is not None:
        raise SceneError("give either 'steps' or 'duration', not both")
    if data["duration"] is not None:
        data["steps"] = max(1, int(round(data["duration"] / solver["dt"])))
        data["duration"] = None  # resolved into steps

    lo, hi = np.asarray(data["domain"]["min"]), np.asarray(data["domain"]["max"])
    if np.any(hi <= lo):
        raise SceneError(
            f"domain.max {hi.tolist()} must exceed domain.min {lo.tolist()} on every axis"
        )
    if np.any(hi - lo < solver["kernel_radius"]):
        raise SceneError("the domain must be at least one kernel radius wide on every axis")
    tolerance = 1e-9 * float(np.max(hi - lo))
    for group in BOX_LISTS:
        for i, box in enumerate(data[group]):
            bmin, bmax = np.asarray(box["min"]), np.asarray(box["max"])
            if np.any(bmax <= bmin):
                raise SceneError(f"{group}[{i}].max must exceed {group}[{i}].min on every axis")
            if np.any(bmin < lo - tolerance) or np.any(bmax > hi + tolerance):
                raise SceneError(
                    f"{group}[{i}] [{bmin.tolist()}, {bmax.tolist()}] lies outside the domain "
                    f"[{lo.tolist()}, {hi.tolist()}]"
                )
            if np.any(np.floor((bmax - bmin) / spacing + 1e-6) < 1):
                raise SceneError(f"{group}[{i}] is thinner than one particle spacing ({spacing})")
    if not data["fluid"] and not data["static"] and not data.get("mesh"):
        raise SceneError("the scene has no particles: add a [[fluid]] box")
    seeded = sum(_lattice_count(b, spacing) for group in BOX_LISTS for b in data[group])
    if seeded > MAX_PARTICLES:
        raise SceneError(
            f"the boxes would seed {seeded:.3g} particles (at most {MAX_PARTICLES:.0e}): "
            "raise particles.spacing or shrink the boxes"
        )
    return Scene(data)


# Far beyond what fits in memory here; checked before any array is made.
MAX_PARTICLES = 100_000_000


def _lattice_count(box, spacing) -> int:
    counts = np.floor((np.asarray(box["max"]) - np.asarray(box["min"])) / spacing + 1e-6)
    return int(np.prod(counts.astype(float)))


def _check_lists(data: dict, dim: int) -> None:
    """Checks of `[[mesh]]`, `[[events]]` and `[[gravity_keys]]` that need the whole scene."""
    for i, entry in enumerate(data.get("mesh", [])):
        if dim != 3:
            raise SceneError(f"mesh[{i}]: meshes need dim = 3")
        entry["rotation"] = entry["rotation"] or [0.0, 0.0, 0.0]
        entry["translation"] = entry["translation"] or [0.0, 0.0, 0.0]
        if entry["role"] == "sheet" and entry["boundary"] != "implicit":
            raise SceneError(f"mesh[{i}]: a sheet is an implicit boundary (boundary = implicit)")
    bodies = {
        e["name"] or f"{kind}{i}"
        for kind in ("static", "mesh")
        for i, e in enumerate(data.get(kind, []))
        if e.get("boundary") == "implicit" and e.get("role", "obstacle") != "fluid"
    }
    for i, event in enumerate(data.get("events", [])):
        if event["group"] in bodies:
            raise SceneError(
                f"events[{i}].group '{event['group']}' is an implicit boundary, which cannot "
                'unlock or be disabled: give it boundary = "particles"'
            )
    keys = data.get("gravity_keys", [])
    for i in range(1, len(keys)):
        if keys[i]["t"] <= keys[i - 1]["t"]:
            raise SceneError(
                f"gravity_keys[{i}].t ({keys[i]['t']}) must be later than gravity_keys[{i - 1}].t"
            )


def _resolve_motion(i: int, raw, dim: int) -> dict:
    """One `[[motion]]` entry with its `[[motion.keys]]`, defaults filled in."""
    label = f"motion[{i}]"
    if not isinstance(raw, dict):
        raise SceneError(f"{label} must be a table")
    raw = dict(raw)
    keys = raw.pop("keys", None)
    for name in raw:
        if name not in LISTS["motion"]:
            valid = [*LISTS["motion"], "keys"]
            raise SceneError(f"unknown key '{label}.{name}'{_hint(name, valid)}")
    entry = _resolve_table(label, raw, LISTS["motion"], dim)
    if not isinstance(keys, list) or not keys:
        raise SceneError(f"{label} needs at least one key: add [[motion.keys]] with t")
    resolved = []
    for k, key in enumerate(keys):
        path = f"{label}.keys[{k}]"
        angle = key.get("rotation") if isinstance(key, dict) else None
        if dim == 2 and isinstance(angle, (int, float)) and not isinstance(angle, bool):
            key = {**key, "rotation": [angle]}  # 2D: one angle, as a number or a list of one
        key = _resolve_table(path, key, MOTION_KEYS, None)
        _zero_or_sized(key, "translation", dim, f"{dim} components (dim = {dim})", path)
        angles = "3 angles in 3D" if dim == 3 else "1 angle in 2D"
        _zero_or_sized(key, "rotation", 3 if dim == 3 else 1, angles, path)
        if resolved and key["t"] <= resolved[-1]["t"]:
            raise SceneError(f"{path}.t ({key['t']}) must be later than {label}.keys[{k - 1}].t")
        resolved.append(key)
    entry["keys"] = resolved
    return entry


def _zero_or_sized(key: dict, name: str, length: int, what: str, path: str) -> None:
    """key[name] zeros where it is not given; a SceneError where it is not `length` long."""
    if key[name] is None:
        key[name] = [0.0] * length
    elif len(key[name]) != length:
        raise SceneError(f"{path}.{name} must have {what}, got {len(key[name])}")


def check_resolution(data: dict, dtype: str) -> None:
    """Refuse a domain so far from the origin that `dtype` cannot resolve positions to 10⁻³
    spacings: float32 at 10⁴ m rounds a step's motion away (the fluid freezes, no error)."""
    magnitude = float(np.max(np.abs([data["domain"]["min"], data["domain"]["max"]])))
    resolution = float(np.finfo(dtype).eps) * magnitude
    spacing = data["particles"]["spacing"]
    if resolution > 1e-3 * spacing:
        raise SceneError(
            f"{dtype} resolves positions near {magnitude:.3g} m only to {resolution:.2g} m "
            f"({resolution / spacing:.2%} of the spacing): use --precision float64 or move the "
            "domain near the origin"
        )


def parse_value(text: str):
    """A `--set` value: a TOML literal (number, bool, array, quoted string) or a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(raw: dict, overrides: dict[str, Any]) -> dict:
    """Set dotted keys (`solver.iterations`, `fluid.0.max`) in a raw scene tree."""
    raw = copy.deepcopy(raw)
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        node = raw
        for depth, part in enumerate(parts[:-1]):
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    raise SceneError(
                        f"--set {dotted}: no entry {part} in '{'.'.join(parts[:depth])}'"
                    )
                node = node[int(part)]
            else:
                node = node.setdefault(part, {})
            if not isinstance(node, (dict, list)):
                raise SceneError(f"--set {dotted}: '{'.'.join(parts[: depth + 1])}' is not a table")
        if isinstance(node, list):
            raise SceneError(f"--set {dotted}: name an entry of '{parts[-2]}' by its index")
        node[parts[-1]] = value
        if parts == ["steps"]:
            node.pop("duration", None)
        if parts == ["duration"]:
            node.pop("steps", None)
    return raw


def thin_walls(data: dict) -> list[str]:
    """One line for each `[[static]]` box one particle thick along an axis where no domain
    wall stands behind it. With lattice masses such a wall is porous to an impact: the fluid
    squeezes between its particles (`docs/solver.md`). Behind a face on a boundary wall the
    walls' ghost lattice continues it, so a one-layer lining of the domain is complete. Akinci
    masses, heavier at a wall's faces, hold one layer as well as two: none is named then."""
    if data["particles"].get("static_mass") == "akinci":
        return []
    spacing = data["particles"]["spacing"]
    lo, hi = np.asarray(data["domain"]["min"], float), np.asarray(data["domain"]["max"], float)
    lined = data["domain"]["walls"] == "boundary"
    lines = []
    for i, box in enumerate(data["static"]):
        if box.get("boundary") == "implicit":  # a distance field has no gaps
            continue
        b_lo, b_hi = np.asarray(box["min"], float), np.asarray(box["max"], float)
        counts = np.floor((b_hi - b_lo) / spacing + 1e-6).astype(int)
        for axis in np.flatnonzero(counts == 1):
            on_wall = lined and (
                abs(b_lo[axis] - lo[axis]) < 1e-9 or abs(b_hi[axis] - hi[axis]) < 1e-9
            )
            if not on_wall:
                name = box["name"] or f"static{i}"
                lines.append(
                    f"static box '{name}' is one particle thick along {'xyz'[axis]}: fluid that "
                    'hits it can pass; give it two layers, boundary = "implicit" (a distance '
                    'field has no gaps) or particles.static_mass = "akinci"'
                )
                break
    return lines


def _toml_scalar(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_scalar(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def dump_toml(data: dict) -> str:
    """TOML text of a resolved scene tree (scalars, vectors, tables, arrays of tables)."""
    lines = []
    tables, arrays = {}, {}
    for key, value in data.items():
        if value is None:
            continue
        if isinstance(value, dict):
            tables[key] = value
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            arrays[key] = value
        elif isinstance(value, list) and not value and key in BOX_LISTS:
            continue
        else:
            lines.append(f"{key} = {_toml_scalar(value)}")
    for key, table in tables.items():
        lines.append(f"\n[{key}]")
        lines.extend(f"{k} = {_toml_scalar(v)}" for k, v in table.items() if v is not None)
    for key, entries in arrays.items():
        for entry in entries:
            lines.append(f"\n[[{key}]]")
            nested = {
                k: v
                for k, v in entry.items()
                if isinstance(v, list) and v and isinstance(v[0], dict)
            }
            lines.extend(
                f"{k} = {_toml_scalar(v)}"
                for k, v in entry.items()
                if v is not None and k not in nested
            )
            for name, items in nested.items():  # [[motion.keys]] after their [[motion]]
                for item in items:
                    lines.append(f"\n[[{key}.{name}]]")
                    lines.extend(
                        f"{k} = {_toml_scalar(v)}" for k, v in item.items() if v is not None
                    )
    return "\n".join(lines) + "\n"
