"""Do mesh containers hold their fluid? Leaks through the shells of the built-in scenes.

- `bunny_container` (shell two particles thick, 1 s while the shell is static): fluid
  particles outside the bunny's surface (winding number below 1/2) by more than half a
  spacing (pressed into the shell's first lattice cell), and by more than the shell's
  thickness (through it), the most in any frame;
- `wine_bottle_gravity` (glass three particles thick, the whole 2 s pour): fluid particles that left
  the bottle below its shoulder (radially outside the glass's outer profile, or under its
  base) the first time they were outside it, i.e. not out of the neck;

the bunny as its scene has it (a particle shell, which unlocks into fluid), the glass as an
implicit body (its scene's default) and as a particle shell; each shell with
`particles.static_mass` lattice and akinci, and with the trajectory's own leak check
(`leaks`, the most in any frame) beside.

    python experiments/containers.py      # table; writes results/containers.json
"""

import json
import sys
from pathlib import Path

import numpy as np
from provenance import provenance

import jpbf
from jpbf.physics import diagnostics
from jpbf.scene import meshes

SCENE_TRANSLATION = {"wine_bottle_gravity": np.array([0.3, 0.04, 0.15])}


def frames_of(name: str, static_mass: str, duration: float, boundary: str | None = None):
    overrides = {"particles.static_mass": static_mass, "duration": duration}
    if boundary:
        overrides["mesh.0.boundary"] = boundary
    scene = jpbf.load(name, overrides)
    built = jpbf.build(scene)
    sim = jpbf.simulator_for(built.config)
    every = scene.data["output"]["save_every"]
    frames = list(sim.frames(built.params, built.state, scene.steps, every))
    changing = diagnostics.changing_groups(built.groups, scene.data, built.state.n_particles)
    leak_map = diagnostics.LeakMap.build(
        np.asarray(built.state.position), np.asarray(built.state.static), built.config, changing
    )
    checks = max(leak_map.count(f.state.position) for f in frames)
    return scene, built, frames, checks


def bunny(static_mass: str) -> dict:
    scene, built, frames, checks = frames_of("bunny_container", static_mass, 0.99)
    entry = scene.data["mesh"][0]
    mesh = meshes.merged(
        meshes.load_meshes(
            meshes.resolve_path(entry["file"], None),
            meshes.transform_matrix(entry["scale"], entry["rotation"], entry["translation"]),
        )
    )
    import trimesh
    from scipy.spatial import cKDTree

    # Distance to the surface from a dense sample of it (about 1 mm apart, a tenth of a spacing).
    surface = cKDTree(trimesh.sample.sample_surface(mesh, 200_000, seed=0)[0])
    spacing = scene.data["particles"]["spacing"]
    fluid = ~np.asarray(built.state.static)
    thickness = (
        entry["thickness"]
        if entry["thickness"] is not None
        else scene.data["solver"]["kernel_radius"]
    )
    into, through = 0, 0
    for frame in frames:
        x = frame.state.position[fluid].astype(np.float64)
        outside = meshes.winding_number(mesh.triangles, x) < 0.5
        if outside.any():
            distance = surface.query(x[outside])[0]
            into = max(into, int(np.sum(distance > 0.5 * spacing)))
            through = max(through, int(np.sum(distance > thickness)))
    return {
        "scene": "bunny_container",
        "boundary": scene.data["mesh"][0]["boundary"],
        "static_mass": static_mass,
        "seconds": 0.99,
        "fluid": int(fluid.sum()),
        "into_shell": into,
        "through_shell": through,
        "leak_check": int(checks),
    }


def bottle(static_mass: str, boundary: str) -> dict:
    scene, built, frames, checks = frames_of("wine_bottle_gravity", static_mass, 2.0, boundary)
    glass, _ = meshes.bottle_profiles()
    outer = glass[1 : np.argmax(glass[:, 1]) + 1]  # up the outside, from the base's rim to the lip
    shoulder = 0.6 - 0.15
    spacing = scene.data["particles"]["spacing"]
    fluid = ~np.asarray(built.state.static)
    first_exit = np.full(int(fluid.sum()), np.nan)  # height of each particle where it first left
    for frame in frames:
        x = (
            frame.state.position[fluid].astype(np.float64)
            - SCENE_TRANSLATION["wine_bottle_gravity"]
        )
        r, y = np.hypot(x[:, 0], x[:, 2]), x[:, 1]
        radius = np.interp(y, outer[:, 1], outer[:, 0])
        out = (r > radius + 0.5 * spacing) | (y < -0.5 * spacing) | (y > 0.6 + 0.5 * spacing)
        new = out & np.isnan(first_exit)
        first_exit[new] = y[new]
    through_wall = int(np.sum(first_exit < shoulder))
    return {
        "scene": "wine_bottle_gravity",
        "boundary": boundary,
        "static_mass": static_mass if boundary == "particles" else None,
        "seconds": 2.0,
        "fluid": int(fluid.sum()),
        "through_shell": through_wall,
        "poured": int(np.sum(~np.isnan(first_exit))),
        "leak_check": int(checks),
    }


def main():
    rows = [bunny(mass) for mass in ("lattice", "akinci")]
    rows += [bottle("lattice", "implicit")]
    rows += [bottle(mass, "particles") for mass in ("lattice", "akinci")]
    for r in rows:
        into = f"{r['into_shell']} more than half a spacing into it, " if "into_shell" in r else ""
        print(
            f"{r['scene']:>19} {r['boundary']:>9} {r['static_mass'] or '':>7}: {into}"
            f"{r['through_shell']} of {r['fluid']} "
            "through the shell, "
            f"leak check {r['leak_check']}"
            + (f", {r['poured']} out of the bottle" if "poured" in r else "")
        )
    out = Path(__file__).parent / "results" / "containers.json"
    out.write_text(json.dumps({"provenance": provenance(), "rows": rows}, indent=1))


if __name__ == "__main__":
    sys.exit(main())
