"""The implicit bodies of a scene as pictures draw them: a body's surface (3D) or outline (2D)
in its own frame, its pose's transform, and the bodies of the scene a trajectory stored, at a
frame's time. `jpbf view`, `jpbf render` and its VTK engine draw from these.
"""

from __future__ import annotations

import functools

import numpy as np

_BOX_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]


def box_outline(lo, hi):
    """The 8 corners [8, 3] and 12 edges [12, 2] of a box."""
    corners = np.asarray(
        [[(hi if (c >> d) & 1 else lo)[d] for d in range(3)] for c in range(8)], float
    )
    return corners, np.asarray(_BOX_EDGES, int)


def body_surface(body, step: int = 1):
    """A body's surface in its own frame as (vertices [V, 3], faces [F, 3]): a box's 12
    triangles, a mesh's sampled field at s = 0 by marching cubes (a sheet's at |s| = a
    third of a cell, a thin shell around it), every `step`-th cell per axis."""
    if body.shape == "box":
        lo = np.subtract(body.center, body.half)
        hi = np.add(body.center, body.half)
        corners, _ = box_outline(lo, hi)
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        faces = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
        return corners, np.asarray(faces, int)
    from skimage.measure import marching_cubes

    field = body.field
    values = np.asarray(field.values, float)
    level = 0.0
    if body.role == "sheet":
        values, level = np.abs(values), field.cell / 3
    vertices, faces, _, _ = marching_cubes(values, level=level, step_size=step)
    return np.asarray(field.origin) + field.cell * vertices, faces


def pose_matrix(p):
    """The 4 × 4 transform of a `bodies.Pose` (None: the identity)."""
    matrix = np.eye(4)
    if p is None:
        return matrix
    rotation = np.asarray(p.rotation, float)
    pivot, move = np.asarray(p.pivot, float), np.asarray(p.move, float)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = pivot + move - rotation @ pivot
    return matrix


def body_outlines(body) -> list:
    """A 2D body's outline in its own frame: closed polygons [K, 2] (a box's rectangle; a
    mesh's field at s = 0, or a sheet's |s| at a third of a cell, by marching squares)."""
    if body.shape == "box":
        (cx, cy), (hx, hy) = body.center, body.half
        return [
            np.array(
                [[cx - hx, cy - hy], [cx + hx, cy - hy], [cx + hx, cy + hy], [cx - hx, cy + hy]]
            )
        ]
    from skimage.measure import find_contours

    field = body.field
    values = np.asarray(field.values, float)
    level = 0.0
    if body.role == "sheet":
        values, level = np.abs(values), field.cell / 3
    # find_contours works in (row, column) = (axis 0, axis 1) of the values' grid.
    return [np.asarray(field.origin) + field.cell * c for c in find_contours(values, level)]


def to_world(pose, points: np.ndarray) -> np.ndarray:
    """Points [K, dim] of a body's frame at a pose (None: where they are)."""
    points = np.asarray(points, float)
    return points if pose is None else np.asarray(pose.to_world(points), float)


@functools.lru_cache(maxsize=4)
def _stored(scene_toml: str, precision: str):
    """(bodies, params, dim), or none where the scene cannot be built again; either kept,
    so that a video does not retry a failed build on every frame."""
    import warnings

    from jpbf.errors import GeometryError, SceneError
    from jpbf.scene.build import bodies_of, build
    from jpbf.scene.loading import parse
    from jpbf.scene.schema import validate

    try:
        scene = validate(parse(scene_toml, "the trajectory's scene"))
        if not bodies_of(scene.data):  # particle shells only: the particles draw them
            return (), None, None
        built = build(scene, dtype=precision)
    except (SceneError, GeometryError, OSError) as err:
        warnings.warn(f"the implicit bodies are not drawn: {err}", stacklevel=3)
        return (), None, None
    return built.config.bodies, built.params, built.config.dim


def stored_bodies(attrs) -> tuple:
    """(bodies, params, dim) of the scene a trajectory stored (its `scene` attribute), built
    once per scene at the trajectory's precision; no bodies where it has none, or where the
    scene cannot be built again (a mesh file moved since: a picture then shows the particles
    alone, and a warning says why)."""

    def text(value):
        return value.decode() if isinstance(value, bytes) else value

    scene = text(attrs.get("scene")) if hasattr(attrs, "get") else None
    if not scene:
        return (), None, None
    return _stored(scene, text(attrs.get("precision")) or "float32")


@functools.lru_cache(maxsize=16)
def _surface_of(body, step: int):
    """`body_surface`, once per body (a video draws the same body every frame)."""
    return body_surface(body, step)


def shapes_at(attrs, t: float, step: int = 1) -> list:
    """Each stored implicit body at time t, in the world: (vertices [V, 3], faces [F, 3]) in
    3D (marching cubes every `step`-th cell), a list of polygons [K, 2] in 2D."""
    from jpbf.physics import bodies as bodies_mod

    found, params, dim = stored_bodies(attrs)
    shapes = []
    for body in found:
        pose = bodies_mod.pose(body, params, t, dim, params.dt.dtype)
        if dim == 3:
            vertices, faces = _surface_of(body, step)
            shapes.append((to_world(pose, vertices), faces))
        else:
            shapes.append([to_world(pose, polygon) for polygon in body_outlines(body)])
    return shapes
