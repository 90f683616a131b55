"""`jpbf view SCENE`: a live window (polyscope) running the scene as it is drawn.

Controls (the seed's, in a polyscope window): the "gravity angle" slider turns gravity about
the z axis (the mouse drags it), `g` (or the button) unlocks every static group so it falls
and becomes fluid, space pauses. The domain's box is drawn as an outline, implicit bodies as
surfaces (a box's faces, a mesh's field at s = 0) that follow their motion, and the window
says what the fluid's colours mean. Gravity and the static mask are traced arrays, so neither
recompiles the step. polyscope is optional (`pip install polyscope`); without it, or
without a display, the command answers with one error line.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from jpbf.viz.bodies import body_surface, box_outline
from jpbf.viz.bodies import pose_matrix as _pose_matrix


class ViewError(RuntimeError):
    """The viewer cannot start here (one line)."""


@dataclasses.dataclass(frozen=True)
class ViewSummary:
    """What a viewer session ended with: frames drawn, static particles left, and the speed
    of the fastest particle that was static at the start (m/s)."""

    frames: int
    static: int
    fastest_formerly_static: float
    bodies: int = 0


def _polyscope():
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ViewError(
            "jpbf view needs a display (DISPLAY is not set); on a headless machine use "
            "`jpbf render --mp4`, or run it under xvfb-run"
        )
    try:
        import polyscope as ps
        import polyscope.imgui as psim
    except ImportError:
        raise ViewError("jpbf view needs polyscope: pip install polyscope") from None
    return ps, psim


def floor_quad(lo, hi, up: int = 1):
    """The domain's floor as a surface: its 4 corners [4, 3] at lo[up] and 2 faces [2, 3]."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    a, b = [d for d in range(3) if d != up]
    corners = np.repeat(lo[None], 4, axis=0)
    for k, (da, db) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
        corners[k, a] = hi[a] if da else lo[a]
        corners[k, b] = hi[b] if db else lo[b]
    return corners, np.asarray([(0, 1, 2), (0, 2, 3)], int)


def view(
    scene,
    frames: int | None = None,
    screenshot=None,
    steps_per_frame: int = 2,
    unlock_at: int | None = None,
) -> ViewSummary:
    """Run `scene` in a window; `frames` stops after that many drawn frames (for tests),
    `screenshot` saves the last one as PNG, `unlock_at` presses `g` at that frame. Returns a
    `ViewSummary`."""
    ps, psim = _polyscope()
    import jax.numpy as jnp

    from jpbf import scene as scene_mod
    from jpbf.physics import events
    from jpbf.simulate.rollout import simulator_for

    built = scene_mod.build(scene)
    if built.config.dim != 3:
        raise ViewError("jpbf view shows 3D scenes; render 2D ones with `jpbf render`")
    try:
        ps.init()
    except Exception as err:  # noqa: BLE001 - GL context failures come as RuntimeError
        raise ViewError(
            f"cannot open a window: {str(err).splitlines()[0] if str(err) else err}"
        ) from None
    ps.set_up_dir("y_up")
    ps.set_ground_plane_mode("none")
    corners, edges = box_outline(
        np.asarray(built.config.domain_min), np.asarray(built.config.domain_max)
    )
    ps.register_curve_network("domain", corners, edges, radius=0.002, color=(0.3, 0.3, 0.3))
    floor, floor_faces = floor_quad(built.config.domain_min, built.config.domain_max)
    ps.register_surface_mesh("floor", floor, floor_faces, color=(0.8, 0.78, 0.74))
    from jpbf.physics import bodies as bodies_mod

    surfaces = []
    for k, body in enumerate(built.config.bodies):
        vertices, faces = body_surface(body)
        surface = ps.register_surface_mesh(
            f"body {k}: {body.name or body.shape}",
            vertices,
            faces,
            color=(0.65, 0.65, 0.65),
            transparency=0.4,
        )
        surfaces.append((body, surface))
    sim = simulator_for(built.config)
    params, state = built.params, built.state
    neighbors = sim.allocate(state)
    import jax

    step = jax.jit(sim.step)
    g0 = np.asarray(params.gravity, float)
    magnitude = float(np.linalg.norm(g0)) or 9.81
    ui = {
        "angle": 0.0,
        "paused": False,
        "frame": 0,
        "state": state,
        "neighbors": neighbors,
        "params": params,
        "unlocked": False,
    }

    def clouds():
        x = np.asarray(ui["state"].position)
        static = np.asarray(ui["state"].static)
        fluid = ps.register_point_cloud("fluid", x[~static], radius=0.004, color=(0.15, 0.45, 0.95))
        speed = np.linalg.norm(np.asarray(ui["state"].velocity)[~static], axis=1)
        ui["top"] = float(speed.max()) if speed.size else 0.0
        fluid.add_scalar_quantity(
            "speed", speed, enabled=True, cmap="viridis", vminmax=(0.0, max(ui["top"], 1e-6))
        )
        t = bodies_mod.frame_time(ui["params"], ui["state"], built.config)
        for body, surface in surfaces:
            p = bodies_mod.pose(body, ui["params"], t, 3, ui["state"].position.dtype)
            surface.set_transform(_pose_matrix(p))
        if static.any():
            ps.register_point_cloud(
                "static", x[static], radius=0.003, color=(0.6, 0.6, 0.6), transparency=0.35
            )
        elif ps.has_point_cloud("static"):
            ps.remove_point_cloud("static")

    fluid_mass = float(params.rest_density) / built.config.lattice.kernel_sum
    was_static = np.asarray(state.static)

    def unlock():
        # Through the events' mechanism: a scene's schedule would otherwise set the static
        # flags back on the next step, and unlocked particles take the fluid's mass.
        ui["state"] = events.unlock_all(ui["state"], fluid_mass)
        ui["unlocked"] = True

    def callback():
        psim.TextUnformatted(
            f"fluid coloured by speed (viridis): 0 to {ui.get('top', 0.0):.3g} m/s; "
            "grey: static particles and bodies; lines: the domain; beige: its floor"
        )
        changed, ui["angle"] = psim.SliderFloat("gravity angle (deg)", ui["angle"], -180.0, 180.0)
        if changed:
            a = math.radians(ui["angle"])
            g = magnitude * np.array([math.sin(a), -math.cos(a), 0.0])
            ui["params"] = dataclasses.replace(
                ui["params"], gravity=jnp.asarray(g, params.gravity.dtype)
            )
        if (
            psim.Button("unlock static (g)")
            or psim.IsKeyPressed(psim.ImGuiKey_G)
            or ui["frame"] == unlock_at
        ):
            unlock()
        if psim.IsKeyPressed(psim.ImGuiKey_Space):
            ui["paused"] = not ui["paused"]
        if not ui["paused"]:
            for _ in range(steps_per_frame):
                ui["state"], ui["neighbors"] = step(ui["params"], ui["state"], ui["neighbors"])
            from jpbf.physics.neighbors import overflowed

            if bool(overflowed(ui["neighbors"])):
                ui["neighbors"] = sim.allocate(ui["state"])
        clouds()
        ui["frame"] += 1

    clouds()
    ps.set_user_callback(callback)
    if frames is None:
        ps.show()
    else:
        for _ in range(frames):
            ps.frame_tick()
        if screenshot:
            ps.screenshot(str(screenshot), transparent_bg=False)
    final = ui["state"]
    speed = np.linalg.norm(np.asarray(final.velocity), axis=1)
    return ViewSummary(
        frames=ui["frame"],
        static=int(np.asarray(final.static).sum()),
        fastest_formerly_static=float(speed[was_static].max()) if was_static.any() else 0.0,
        bodies=len(surfaces),
    )
