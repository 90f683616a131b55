"""Static bodies as implicit boundaries: a distance field per body, its rest lattice in the
density constraint, collision along the field's gradient, friction, and a leak count.

Every `[[static]]` box and every `[[mesh]]` container, obstacle or sheet is, by default
(`boundary = "implicit"`), a distance field D(x) in the body's own frame (where it was
seeded; `[[motion]]` moves the frame): D > 0 outside the body, D < 0 inside, |∇D| = 1.

* Boxes: the exact signed distance of a box.
* Meshes: the signed distance to the triangles, its sign from the generalised winding number
  (libigl's `signed_distance`, so open and non-watertight meshes work; holes closed where the
  winding number is ½), sampled once on a grid around the mesh (`SampledField`, cached by
  the mesh's hash) and read by trilinear interpolation, its gradient the interpolant's. A
  body is then made from the mesh's signed distance s: `obstacle` D = s (the solid
  inside), `container` D = |s − t/2| − t/2 (a shell of thickness t outside the surface),
  `sheet` D = |s| − t/2 (the surface itself, thickness t ≥ 0, fluid held on either side: an
  open sheet stays open).

Each step, every fluid particle takes one boundary plane from each body: the field is
traced from the particle's position x toward its prediction x* (sphere tracing in the body's
frame, which moves from its pose at t to its pose at t + dt), and the plane is the field's
tangent plane where the trace stopped: d(y) = D(p) + n·(y − p) with n = ∇D(p). A particle
can therefore not pass a body between two steps, however thin the body: the trace stops
`margin` before the surface on the particle's own side. Within the step each plane stands
for its body, as the domain's planes stand for the walls (`walls`), and the planes' terms
add up:

* the constraint: the rest lattice continued beyond the plane, C_i = ρ_i/ρ0 + φ_w + φ_b − 1
  with φ_b = `planar_fraction`(d) (the one-wall term of `walls.WallTable`), ∇φ_b = φ_b'(d) n
  in ∇_i C_i and λ_i ∇φ_b in Δp_i. A box counts its own lattice cells instead
  (`box_fraction`, exact at its edges and corners), and a mesh container or obstacle its
  density map (`density_maps`, the kernel's share of the body), each through a density
  plane of its own whose φ and direction are the body's at x* (`plane_roles`);
* the collision response after each iteration: fluid is kept `margin` (half a spacing, the
  first lattice layer) on its side of the plane, moved along n; after the iterations, the
  true field pushes out along ∇D whatever the plane missed (a sharp edge, a hole's rim).
  The trace's last D bounds D anywhere near it (`Reach`), so these reads and the leak test
  skip the particles the bound already answers (most of them, away from the walls).

Leaks are counted every step, independently of the response (`leak_mask`): a fluid particle
that ends inside a body, or whose move passes through one (traced), is a leak.

Taking the tangent plane once a step is exact on flat faces; on a curved surface of radius
R it is off by δ²/2R for a move δ within the step (10⁻⁴ spacings for δ = 0.1 spacing and R
= 14 spacings). Counted by the tangent plane (`density = "plane"`), a mesh's convex edge or
corner would hold more lattice than the body does and a concave corner of one body less;
the density map counts both (measured in docs/boundaries.md). Where two bodies meet, their
shares overlap by the lattice beyond both (overlapping boxes with one motion excepted:
`box_overlaps`).

Friction (`Params.friction`, 0: compiled out): a boundary viscosity against the boundary's
velocity, XSPH's form with the body's rest lattice as the neighbours, Δv_i = −min(1, ν_b dt/h²
φ_b) (v_i − v_b)_t over the tangential part (the constraint owns the normal one), with ν_b =
friction in m²/s: a shear stress across the kernel's layer, scaled so that a fitted value
can carry over to other h and dt (docs/boundaries.md measures how far it does). The domain's
walls each take their own φ, at rest (v = 0).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jpbf.native import autodiff
from jpbf.physics.state import frame_time, step_time  # noqa: F401  (bodies.step_time)

# Sphere-tracing steps from x toward x* (each one evaluation of the field): a flat face is
# reached in one, a curved one in two or three.
TRACE_STEPS = 4


@dataclasses.dataclass(frozen=True, eq=False)
class SampledField:
    """A signed distance on a regular grid, in the body's frame.

    Attributes:
      origin: the grid's first node, m.
      cell: the node spacing, m.
      values: [*shape] float32: s at each node.
      digest: a hash of the mesh and the grid (equality and hashing go by it, so that a
        Config holding the field stays hashable and cheap to compare).
      unsigned_cells: [*(shape − 1)] uint8, or None: cells whose corners are read as |s|.
        An open sheet's sign (the nearest face's pseudonormal) flips across the planes of
        its open edges, away from the sheet, where |s| does not vanish; interpolating the
        signed values there would put a false surface in the cell.
    """

    origin: tuple
    cell: float
    values: np.ndarray
    digest: str
    unsigned_cells: np.ndarray | None = None

    def __hash__(self):
        return hash(self.digest)

    def __eq__(self, other):
        return isinstance(other, SampledField) and other.digest == self.digest

    @property
    def shape(self) -> tuple:
        return self.values.shape

    @property
    def nbytes(self) -> int:
        flags = 0 if self.unsigned_cells is None else self.unsigned_cells.nbytes
        return int(self.values.nbytes + flags)


@dataclasses.dataclass(frozen=True)
class Body:
    """One static body (static configuration: a Config holds a tuple of them).

    Attributes:
      name: the group name of the scene entry it came from.
      shape: "box" (`center`, `half` in the body frame) or "mesh" (`field`).
      role: "obstacle", "container" or "sheet": how the signed distance s becomes the
        body's distance D (module docstring); a box is an obstacle.
      thickness: t of a container or sheet, m.
      motion: the index of its `[[motion]]` in the Params motion keys, −1 if it never moves.
      center: a box's centre, m.
      half: a box's half extents, m.
      field: a mesh's `SampledField`.
      density: a container's or obstacle's density map (`density_maps`, a `SampledField`
        of δ), or None: its traced plane counts its density.
      bounds: a mesh's bounding box (low corner, high corner), m.
      hull: a mesh's convex hull's vertices, m (where a motion's extremes are checked).
      overlaps: a box's corrections for the later boxes it overlaps (with the same motion),
        as (sign, low corner, high corner) boxes in its frame: its density counts the box
        less what later boxes count (inclusion–exclusion over their intersections with it),
        so that overlapping boxes count their lattice once (`box_overlaps`).
    """

    name: str
    shape: str
    role: str = "obstacle"
    thickness: float = 0.0
    motion: int = -1
    center: tuple = ()
    half: tuple = ()
    field: SampledField | None = None
    density: SampledField | None = None
    bounds: tuple = ()
    hull: tuple = ()
    overlaps: tuple = ()


# Inclusion–exclusion over the later boxes a box overlaps: 2^k terms.
MAX_OVERLAPPING_BOXES = 6


def box_overlaps(boxes: list) -> list:
    """`Body.overlaps` for each of a scene's boxes, in order: for box A and the set L of the
    later boxes with A's motion that overlap it, the terms of A \\ ∪L = Σ_{S ⊆ L} (−1)^|S|
    A ∩ ⋂S beyond A itself (each an axis-aligned box, empty ones left out)."""
    out = []
    for i, a in enumerate(boxes):
        lo_a = np.asarray(a.center) - np.asarray(a.half)
        hi_a = np.asarray(a.center) + np.asarray(a.half)
        later = []
        for b in boxes[i + 1 :]:
            lo = np.maximum(lo_a, np.asarray(b.center) - np.asarray(b.half))
            hi = np.minimum(hi_a, np.asarray(b.center) + np.asarray(b.half))
            if b.motion == a.motion and np.all(hi > lo):
                later.append((lo, hi))
        if len(later) > MAX_OVERLAPPING_BOXES:
            raise ValueError(
                f"static box '{a.name}' overlaps {len(later)} later boxes (at most "
                f"{MAX_OVERLAPPING_BOXES}): merge them"
            )
        terms = []
        for k in range(1, len(later) + 1):
            for subset in itertools.combinations(later, k):
                lo = np.max([c[0] for c in subset], axis=0)
                hi = np.min([c[1] for c in subset], axis=0)
                if np.all(hi > lo):
                    terms.append((float((-1) ** k), tuple(lo.tolist()), tuple(hi.tolist())))
        out.append(tuple(terms))
    return out


def box_body(name: str, box_min, box_max, motion: int = -1) -> Body:
    lo, hi = np.asarray(box_min, float), np.asarray(box_max, float)
    return Body(
        name=name,
        shape="box",
        motion=motion,
        center=tuple(float(v) for v in (lo + hi) / 2),
        half=tuple(float(v) for v in (hi - lo) / 2),
    )


# ----------------------------------------------------------------------------- fields


def box_distance(x, center, half):
    """Signed distance [N] of points [N, dim] to a box, and its gradient [N, dim]."""
    offset = x - jnp.asarray(center, x.dtype)
    side = jnp.where(offset < 0, -1.0, 1.0).astype(x.dtype)
    q = jnp.abs(offset) - jnp.asarray(half, x.dtype)
    outside = jnp.maximum(q, 0.0)
    outside_sq = _dot(outside, outside)
    is_out = outside_sq > 0
    norm = jnp.sqrt(jnp.where(is_out, outside_sq, 1.0))
    deepest = jnp.max(q, axis=1)
    distance = jnp.where(is_out, norm, deepest)
    nearest_face = jax.nn.one_hot(jnp.argmax(q, axis=1), x.shape[1], dtype=x.dtype)
    gradient = side * jnp.where(is_out[:, None], outside / norm[:, None], nearest_face)
    return distance, gradient


def sample_field(
    field: SampledField, x, gradient: bool = True, compiled: bool = False, active=None
):
    """s [N] and ∇s [N, dim] of a `SampledField` at points [N, dim]: trilinear between
    nodes (|s| at a flagged cell's corners), and the interpolant's own gradient
    (renormalised), so that a step along it changes s as the field says; beyond the grid,
    |s| grows by the distance to it. Without `gradient`, ∇s is None.

    `compiled`: the values from jpbf/native/fields.cc (the same formulas), the derivatives
    from this function's pure-JAX form. `active` [N] bool (compiled only; None: all): the
    points read, the others left unread (s and ∇s 0) for a caller that knows their answer."""
    if compiled:
        s, grad = _compiled_sample(field, x, active)
        return s, grad if gradient else None
    return _pure_sample(field, x, gradient)


def _pure_sample(field: SampledField, x, gradient: bool = True):
    values = jnp.asarray(field.values, x.dtype)
    shape = np.asarray(field.shape)
    dim = x.shape[1]
    origin = jnp.asarray(field.origin, x.dtype)
    u = (x - origin) / field.cell
    top = jnp.asarray(shape - 1, x.dtype)
    inside = jnp.clip(u, 0.0, top)
    beyond = (u - inside) * field.cell
    base = jnp.minimum(jnp.floor(inside), top - 1).astype(jnp.int32)
    frac = inside - base
    absolute = None
    if field.unsigned_cells is not None:
        flags = jnp.asarray(field.unsigned_cells)
        absolute = flags[tuple(base[:, d] for d in range(dim))] != 0
    s = jnp.zeros(x.shape[0], x.dtype)
    slope = [jnp.zeros(x.shape[0], x.dtype) for _ in range(dim)]
    for corner in np.ndindex(*([2] * dim)):
        factors = [frac[:, d] if c else 1.0 - frac[:, d] for d, c in enumerate(corner)]
        value = values[tuple(base[:, d] + c for d, c in enumerate(corner))]
        if absolute is not None:
            value = jnp.where(absolute, jnp.abs(value), value)
        weight = functools.reduce(lambda a, b: a * b, factors)
        s = s + weight * value
        if not gradient:
            continue
        for d, c in enumerate(corner):
            others = [f for k, f in enumerate(factors) if k != d]
            partial = functools.reduce(lambda a, b: a * b, others, 1.0)
            slope[d] = slope[d] + (1.0 if c else -1.0) * partial * value
    beyond_sq = jnp.sum(beyond * beyond, axis=1)
    out = beyond_sq > 0  # the square root's derivative at 0 is infinite: take it of 1 there
    gap = jnp.sqrt(jnp.where(out, beyond_sq, 1.0))
    sign = jnp.where(s < 0, -1.0, 1.0).astype(x.dtype)
    s = s + jnp.where(out, sign * gap, 0.0)
    if not gradient:
        return s, None
    gradient = jnp.stack(slope, axis=1) / field.cell
    gradient = gradient + jnp.where(out[:, None], sign[:, None] * beyond / gap[:, None], 0.0)
    length = _norm(gradient, keepdims=True)
    gradient = gradient / jnp.maximum(length, 1e-12)
    return s, gradient


def _field_arrays(field: SampledField, dtype):
    """A field's nodes in `dtype` and its unsigned-cell flags (empty: none), as the compiled
    calls take them."""
    flags = field.unsigned_cells
    return (
        np.asarray(field.values, np.dtype(dtype)),
        np.zeros((0,), np.uint8) if flags is None else np.asarray(flags, np.uint8),
    )


def _compiled_sample_call(field: SampledField, x, active=None):
    from jpbf import native

    return native.sample_field(
        *_field_arrays(field, x.dtype), x, origin=field.origin, cell=field.cell, active=active
    )


def _pure_read(field: SampledField, x, active=None):
    """`_pure_sample` with its gradient, 0 where `active` (None: all) is False: what the
    compiled read returns."""
    s, grad = _pure_sample(field, x)
    if active is None:
        return s, grad
    return jnp.where(active, s, 0.0), jnp.where(active[:, None], grad, 0.0)


# The compiled read; its derivatives are the pure-JAX trilinear read's.
_compiled_sample = autodiff.with_pure_derivatives(_compiled_sample_call, _pure_read)

# D of a point a gated read left unread (`Reach`): beyond any margin or kernel.
UNREAD = 1e30


def distance(body: Body, x, gradient: bool = True, compiled: bool = False, active=None):
    """The body's distance D [N] at points [N, dim] in its frame (< 0 inside), and ∇D (None
    without `gradient`). A sheet's D = |s| − t/2 is the distance from the sheet on either
    side: fluid on each side is held there. `active` (None: all) as `sample_field`'s: the
    points left unread get D = `UNREAD` and ∇D = 0."""
    if body.shape == "box":
        d, grad = box_distance(x, body.center, body.half)
        return d, grad if gradient else None
    s, grad = sample_field(body.field, x, gradient, compiled, active)
    if body.role == "obstacle":
        d = s
    else:
        middle = 0.5 * body.thickness if body.role == "container" else 0.0
        side = jnp.where(s < middle, -1.0, 1.0).astype(x.dtype)
        d = side * (s - middle) - 0.5 * body.thickness
        grad = side[:, None] * grad if gradient else None
    if active is not None and compiled:
        d = jnp.where(active, d, UNREAD)
    return d, grad


def body_distance_values(s: np.ndarray, role: str, thickness: float) -> np.ndarray:
    """`distance`'s D from a mesh's signed distance s at grid nodes (NumPy, float64)."""
    s = np.asarray(s, np.float64)
    if role == "obstacle":
        return s
    middle = 0.5 * thickness if role == "container" else 0.0
    return np.abs(s - middle) - 0.5 * thickness


def compiled_fields(config) -> bool:
    """Whether the bodies' fields are read by the compiled sampler (the native pair
    backend's platform)."""
    from jpbf.physics.solver import pair_backend

    return pair_backend(config) == "native"


# ----------------------------------------------------------------------------- poses


class Pose(NamedTuple):
    """A rigid pose: world = pivot + move + rotation (x − pivot), x in the body's frame."""

    rotation: jax.Array  # [dim, dim]
    move: jax.Array  # [dim]
    pivot: jax.Array  # [dim]

    def to_body(self, world):
        return self.pivot + (world - self.pivot - self.move) @ self.rotation

    def to_world(self, x):
        return self.pivot + self.move + (x - self.pivot) @ self.rotation.T

    def direction_to_world(self, n):
        return n @ self.rotation.T


def pose(body: Body, params, t, dim: int, dtype) -> Pose | None:
    """The body's pose at time t (None: it never moves)."""
    if body.motion < 0:
        return None
    from jpbf.physics import motion

    g = body.motion
    rotation, move = motion.pose(
        params.motion_times[g], params.motion_translation[g], params.motion_rotation[g], t
    )
    return Pose(rotation.astype(dtype), move.astype(dtype), params.motion_pivot[g].astype(dtype))


def poses_at(params, t, config, dtype) -> tuple:
    """Every body's pose at time t (None for a body that never moves), each motion group's
    evaluated once: the bodies of one group share it, and so does every use of it in a step
    (a reverse pass then carries the motion keys' cotangents back through one evaluation,
    not one per body and use)."""
    by_group: dict = {}
    out = []
    for body in config.bodies:
        if body.motion >= 0 and body.motion not in by_group:
            by_group[body.motion] = pose(body, params, t, config.dim, dtype)
        out.append(by_group.get(body.motion))
    return tuple(out)


class StepPoses(NamedTuple):
    """The bodies' poses over one step: at its start t and at t + dt (`poses_at`)."""

    before: tuple
    after: tuple


def step_poses(params, state, config, dtype=None) -> StepPoses:
    """The bodies' poses at the step's start and end, each group's evaluated once."""
    dtype = state.position.dtype if dtype is None else dtype
    t = step_time(params, state)
    return StepPoses(
        poses_at(params, t, config, dtype), poses_at(params, t + params.dt, config, dtype)
    )


def _to_body(p: Pose | None, world):
    return world if p is None else p.to_body(world)


def _norm(v, keepdims: bool = False):
    """|v| over the last axis, its derivative 0 rather than NaN where v = 0 (a particle on
    the floor, whose prediction the wall clamps back onto itself, moves by exactly 0)."""
    square = _dot(v, v, keepdims)
    positive = square > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, square, 1.0)), 0.0)


def _dot(a, b, keepdims: bool = False):
    """Σ_k a_k b_k over the last axis (a few components), written out: XLA's CPU reduction
    of a 2- or 3-long axis is a separate kernel costing 10 μs at 4 000 particles, where the
    sum of products fuses into the elementwise work around it."""
    total = functools.reduce(
        lambda x, y: x + y, [a[..., k] * b[..., k] for k in range(a.shape[-1])]
    )
    return total[..., None] if keepdims else total


# ----------------------------------------------------------------------------- planes


class Planes(NamedTuple):
    """Each particle's boundary planes for one step, d(y) = normal·y + offset (world frame),
    in the order and with the roles `plane_roles` gives.

    Attributes:
      normal: [N, P, dim] unit normals, pointing out of the bodies.
      offset: [N, P].
    """

    normal: jax.Array
    offset: jax.Array

    def packed(self):
        """[N, P, dim + 1]: (normal, offset), as the compiled passes take them."""
        return jnp.concatenate([self.normal, self.offset[..., None]], axis=-1)

    @classmethod
    def unpacked(cls, packed):
        return cls(packed[..., :-1], packed[..., -1])

    def distance(self, position):
        """[N, P] each plane's d at positions [N, dim]."""
        return _dot(self.normal, position[:, None, :]) + self.offset


def trace(body: Body, start, end, margin: float, steps: int = TRACE_STEPS, compiled=False):
    """Sphere tracing from `start` toward `end` [N, dim] (body frame): the last point of the
    segment whose distance is still ≥ `margin` as far as `steps` evaluations find, never
    past it (D is 1-Lipschitz). Returns (that point, its D, its ∇D). `compiled`: a mesh's
    trace runs in jpbf/native/fields.cc, its derivatives this function's pure-JAX form."""
    if compiled and body.shape == "mesh":
        return _compiled_trace(body, float(margin), int(steps), start, end)
    return _pure_trace(body, float(margin), int(steps), start, end)


def _pure_trace(body: Body, margin: float, steps: int, start, end):
    delta = end - start
    length = _norm(delta)
    moving = length > 0  # a move of 0 stays put whatever the fraction (and 1/0's tangent is NaN)
    inverse = jnp.where(moving, 1.0 / jnp.where(moving, length, 1.0), 0.0)

    def advance(_, s):  # a fori_loop, not unrolled: 7.6x faster to run, quicker to compile
        d, _ = distance(body, start + s[:, None] * delta, gradient=False)
        return jnp.minimum(1.0, s + jnp.maximum(d - margin, 0.0) * inverse)

    s = jax.lax.fori_loop(0, steps, advance, jnp.zeros(start.shape[0], start.dtype))
    point = start + s[:, None] * delta
    d, normal = distance(body, point)
    return point, d, normal


def _trace_role(body: Body) -> tuple:
    """How a compiled call takes D from the field's s: (absolute, middle, half thickness)."""
    absolute = body.role != "obstacle"
    middle = 0.5 * body.thickness if body.role == "container" else 0.0
    return absolute, middle, 0.5 * body.thickness


def _compiled_trace_call(body: Body, margin: float, steps: int, start, end):
    from jpbf import native

    return native.trace_field(
        *_field_arrays(body.field, start.dtype),
        start,
        end,
        origin=body.field.origin,
        cell=body.field.cell,
        margin=margin,
        steps=steps,
        role=_trace_role(body),
    )


# The compiled sphere tracing; its derivatives are the pure-JAX tracing's.
_compiled_trace = autodiff.with_pure_derivatives(_compiled_trace_call, _pure_trace, static=3)


def fused_contact(body: Body, compiled: bool) -> bool:
    """Whether a body's trace and its density map's read run as one compiled call: a mesh
    read by compiled code whose map lies on its distance's grid (as `density_maps` builds
    it)."""
    density = body.density
    return (
        compiled
        and body.shape == "mesh"
        and density is not None
        and density.shape == body.field.shape
        and density.origin == body.field.origin
        and density.cell == body.field.cell
    )


def _pure_contact(body: Body, margin: float, steps: int, start, end):
    """`trace` toward `end` and the density map's δ, ∇δ at `end` (body frame)."""
    point, d, normal = _pure_trace(body, margin, steps, start, end)
    delta, grad = _pure_sample(body.density, end)
    return point, d, normal, delta, grad


def _compiled_contact_call(body: Body, margin: float, steps: int, start, end):
    from jpbf import native

    field, density = body.field, body.density
    return native.contact_field(
        *_field_arrays(field, start.dtype),
        *_field_arrays(density, start.dtype),
        start,
        end,
        origin=field.origin,
        cell=field.cell,
        margin=margin,
        steps=steps,
        role=_trace_role(body),
    )


# The trace and the map's read in one compiled call (one pass over the particles, the map
# read where the trace's last read found the cell); derivatives the pure-JAX pair's.
_compiled_contact = autodiff.with_pure_derivatives(_compiled_contact_call, _pure_contact, static=3)


# What a plane does (bits): keep fluid on its side, and count its rest lattice.
COLLIDE, DENSITY = 1, 2


def has_density_plane(body: Body) -> bool:
    """Whether a body's density comes through a density plane of its own (a box's cells, a
    mesh's density map) rather than through its traced plane."""
    return body.shape == "box" or body.density is not None


def plane_roles(config) -> tuple:
    """The role of each of a step's planes (`Planes`' second axis): every body's traced
    plane, in order, then one density plane per box (`box_fraction`) or mapped mesh
    (`density_maps`). A traced plane without a density plane of its body does both."""
    traced = tuple(COLLIDE if has_density_plane(b) else COLLIDE | DENSITY for b in config.bodies)
    return traced + tuple(DENSITY for b in config.bodies if has_density_plane(b))


def density_plane_of(config) -> tuple:
    """For each body, the index of the plane that carries its density."""
    out, extra = [], len(config.bodies)
    for index, body in enumerate(config.bodies):
        if has_density_plane(body):
            out.append(extra)
            extra += 1
        else:
            out.append(index)
    return tuple(out)


def _cell_fractions(y, lo, hi, spacing):
    """The fraction [...] of the lattice cell [y − s/2, y + s/2] inside [lo, hi] along one
    axis, and its derivative in y."""
    top = jnp.minimum(y + 0.5 * spacing, hi)
    bottom = jnp.maximum(y - 0.5 * spacing, lo)
    overlap = top - bottom
    inside = overlap > 0
    slope = (y + 0.5 * spacing < hi).astype(y.dtype) - (y - 0.5 * spacing > lo).astype(y.dtype)
    return jnp.where(inside, overlap, 0.0) / spacing, jnp.where(inside, slope, 0.0) / spacing


def _lattice_offsets(dim: int, spacing: float, h: float):
    """The rest lattice's points within h of a particle (itself included) as integer offsets
    [J, dim], and each one's density as a fraction of ρ0 [J] (they sum to 1)."""
    from jpbf.physics import walls
    from jpbf.physics.state import lattice_points

    points = lattice_points(dim, spacing, h)
    r2 = np.sum(points**2, axis=1)
    inside = r2 < h * h
    offsets = np.rint(points[inside] / spacing).astype(np.int64)
    weight = walls.wall_table(dim, spacing, h).scale * (h * h - r2[inside]) ** 3
    return offsets, weight


def box_fraction(body: Body, x, config):
    """φ [N] and ∇φ [N, dim] of a box at points [N, dim] in its frame: the rest lattice
    around each particle (its own, aligned with the box's axes) continued into the box, each
    lattice point weighted by the fraction of its cell inside the box: a density map in the
    sense of Koschier & Bender (2017), summed on the lattice.

    On a face it depends on the distance d alone, not on where along the face the particle
    is; at the lattice's distances (d = s/2, 3s/2, …) it is the walls' one-wall term, and
    linear in d between them. It holds no more than the box: at a convex edge or corner the
    cells beyond the box count nothing (the tangent plane counted the whole half-space, 3×
    the box diagonal to an edge).
    A seed on a lattice reads ρ/ρ0 + φ ≤ 1 beside it (= 1 where the lattice meets the faces
    at half a spacing), so it starts at rest. A static box is clipped to the domain, whose
    walls count what lies beyond them."""
    lo = np.asarray(body.center) - np.asarray(body.half)
    hi = np.asarray(body.center) + np.asarray(body.half)
    phi, grad = 0.0, 0.0
    for sign, low, high in ((1.0, lo, hi), *body.overlaps):  # overlaps: counted once
        if body.motion < 0:
            low = np.maximum(low, config.domain_min)
            high = np.minimum(high, config.domain_max)
        term, slope = _cell_sum(x, np.asarray(low), np.asarray(high), config)
        phi, grad = phi + sign * term, grad + sign * slope
    return phi, grad


def _cell_sum(x, lo, hi, config):
    """`box_fraction`'s φ and ∇φ of one box [lo, hi]."""
    spacing, h = config.spacing, config.kernel_radius
    offsets, weight = _lattice_offsets(config.dim, spacing, h)
    reach = int(np.ceil(h / spacing))
    rows = jnp.arange(-reach, reach + 1, dtype=x.dtype) * spacing
    fraction, slope = [], []
    for a in range(config.dim):  # each axis's fractions at the 2·reach + 1 lattice rows
        f, g = _cell_fractions(x[:, a, None] + rows, float(lo[a]), float(hi[a]), spacing)
        column = offsets[:, a] + reach
        fraction.append(f[:, column])  # [N, J]
        slope.append(g[:, column])
    weight = jnp.asarray(weight, x.dtype)
    product = functools.reduce(lambda a, b: a * b, fraction)
    phi = jnp.sum(weight * product, axis=1)
    grad = []
    for a in range(config.dim):
        others = functools.reduce(
            lambda u, v: u * v, [f for k, f in enumerate(fraction) if k != a], 1.0
        )
        grad.append(jnp.sum(weight * others * slope[a], axis=1))
    return phi, jnp.stack(grad, axis=1)


@functools.lru_cache(maxsize=16)
def _planar_table(dim: int, spacing: float, h: float):
    """φ(d) of a plane on a grid of d over [0, h − s/2] (φ = 0 beyond), float64."""
    from jpbf.physics import walls

    table = walls.wall_table(dim, spacing, h)
    d = np.linspace(0.0, h - 0.5 * spacing, 513)
    z = d[:, None, None] + np.asarray(table.offsets)[:, None]
    q2 = np.asarray([q for q, _ in table.plane_terms[0]])
    m = np.asarray([c for _, c in table.plane_terms[0]])
    phi = np.sum(table.scale * m * np.maximum(h * h - q2 - z * z, 0.0) ** 3, axis=(1, 2))
    return d, phi


def planar_distance(target, config):
    """The distance d [...] at which a plane's φ(d) is `target` (0 at or above φ(0), h − s/2
    at or below 0): a lookup, then two Newton steps on `planar_fraction` (which carry the
    derivative, 1/φ'(d))."""
    d_grid, phi_grid = _planar_table(config.dim, config.spacing, config.kernel_radius)
    far = float(d_grid[-1])
    guess = jnp.interp(
        jax.lax.stop_gradient(target),
        jnp.asarray(phi_grid[::-1], target.dtype),
        jnp.asarray(d_grid[::-1], target.dtype),
    )
    top = float(phi_grid[0])
    live = (target > 0) & (target < top)
    d = guess
    for _ in range(2):
        phi, slope = planar_fraction(d, config)
        falling = live & (slope < 0)
        step = jnp.where(falling, (phi - target) / jnp.where(falling, slope, -1.0), 0.0)
        d = jnp.clip(d - step, 0.0, far)
    return jnp.where(target <= 0, far, jnp.where(target >= top, 0.0, d))


def _density_plane(body: Body, p: Pose | None, position, config, fallback):
    """A box's density as a plane (normal [N, dim], offset [N]) at `position` (world): the
    plane through whose `planar_fraction` the box's `box_fraction` and its direction are
    read at that point (its slope there is the plane's: exact on a face, first order at an
    edge within the step). Where the box is out of reach, `fallback` (its traced normal)."""
    phi, grad = box_fraction(body, _to_body(p, position), config)
    grad = grad if p is None else p.direction_to_world(grad)
    square = _dot(grad, grad, keepdims=True)
    reached = square > 0  # exactly 0 where no cell of the box is in reach
    length = jnp.sqrt(jnp.where(reached, square, 1.0))  # (√ has no derivative at 0)
    normal = jnp.where(reached, -grad / length, fallback)
    d = planar_distance(phi, config)
    return normal, d - _dot(normal, position)


def _mapped_density_plane(body: Body, p: Pose | None, position, config, fallback, read=None):
    """A mapped mesh's density as a plane at `position` (world): δ and ∇δ of its map
    (`density_maps`), the plane whose `planar_fraction` counts the body's lattice there.
    Where the map is flat (nothing in reach, or more than a plane can hold), `fallback`.
    `read`: (δ, ∇δ) at `position` (body frame) where a fused call read them already."""
    if read is None:
        read = sample_field(body.density, _to_body(p, position), compiled=compiled_fields(config))
    delta, grad = read
    grad = grad if p is None else p.direction_to_world(grad)
    reached = _dot(grad, grad, keepdims=True) > 0.5
    normal = jnp.where(reached, grad, fallback)
    return normal, delta - _dot(normal, position)


def _with_density_planes(poses, position, config, normals, offsets, reads=None) -> Planes:
    """The bodies' traced planes (`normals`, `offsets`, one per body) and after them each
    box's or mapped mesh's density plane at `position` for its pose in `poses` (one per
    body, `poses_at`; `plane_roles`' order). `reads`: body index → its map's (δ, ∇δ) at
    `position`, read already."""
    normals, offsets = list(normals), list(offsets)
    reads = reads or {}
    for b, body in enumerate(config.bodies):
        if has_density_plane(body):
            p = poses[b]
            if body.shape == "box":
                normal, offset = _density_plane(body, p, position, config, normals[b])
            else:
                normal, offset = _mapped_density_plane(
                    body, p, position, config, normals[b], reads.get(b)
                )
            normals.append(normal)
            offsets.append(offset)
    return Planes(jnp.stack(normals, axis=1), jnp.stack(offsets, axis=1))


class Reach(NamedTuple):
    """Where each particle's trace of each body stopped in a step (`point` [N, dim], the
    body's frame) and D there (`d` [N]), one entry per body (None where a body's reads are
    not gated, `gated`). A sampled field's D changes by at most `lipschitz` per unit length
    (the multilinear interpolant of a distance's nodes, plus 1 beyond the grid), so D ≥
    `floor` anywhere: the step's reads after the passes skip the particles a floor already
    answers, exactly."""

    point: tuple
    d: tuple

    def floor(self, b: int, x, spacing: float):
        """[N] a lower bound on body b's D at points x [N, dim] (its frame), less a
        thousandth of a spacing for its own rounding."""
        point, d, slope, slack = self.bounds(b, spacing)
        gap = _norm(jax.lax.stop_gradient(x - point))
        return jax.lax.stop_gradient(d - slope * gap - slack)

    def bounds(self, b: int, spacing: float) -> tuple:
        """(point, d, slope, slack) of body b: `floor`'s D(x) ≥ d − slope·|x − point| − slack,
        as the compiled leak test takes it."""
        point = self.point[b]
        return point, self.d[b], lipschitz(point.shape[1]), 1e-3 * spacing


def lipschitz(dim: int) -> float:
    """A bound on |∇D| of a sampled field: √dim within the grid, where each axis's slope is
    a mean of node differences no steeper than the distance between the nodes, and 1 more
    for the extension beyond it."""
    return float(np.sqrt(dim)) + 1.0


def gated(body: Body, config) -> bool:
    """Whether a body's reads after the passes skip what `Reach` answers: a mesh read by
    compiled code, without unsigned cells (whose |s| breaks the Lipschitz bound)."""
    return body.shape == "mesh" and compiled_fields(config) and body.field.unsigned_cells is None


def contact_planes(params, state, predicted, config, poses: StepPoses | None = None):
    """(every particle's plane of every body (module docstring), at x* for the pose at
    t + dt, traced from x at the pose at t; where the traces stopped, `Reach`). `poses`:
    the step's (`step_poses`), computed here if not given."""
    poses = step_poses(params, state, config, predicted.dtype) if poses is None else poses
    margin = body_margin(config)
    compiled = compiled_fields(config)
    normals, offsets, points, ds, reads = [], [], [], [], {}
    for b, body in enumerate(config.bodies):
        before, after = poses.before[b], poses.after[b]
        start = _to_body(before, state.position)
        end = _to_body(after, predicted)
        if fused_contact(body, compiled):
            point, d, gradient, *reads[b] = _compiled_contact(
                body, float(margin), TRACE_STEPS, start, end
            )
        else:
            point, d, gradient = trace(body, start, end, margin, compiled=compiled)
        at_end = d + _dot(gradient, end - point)  # the plane's d at x*
        world_normal = gradient if after is None else after.direction_to_world(gradient)
        normals.append(world_normal)
        offsets.append(at_end - _dot(world_normal, predicted))
        kept = gated(body, config)
        points.append(point if kept else None)
        ds.append(d if kept else None)
    planes = _with_density_planes(poses.after, predicted, config, normals, offsets, reads)
    return planes, Reach(tuple(points), tuple(ds))


def frame_planes(params, state, config, t=None) -> Planes:
    """Every particle's tangent plane of every body at its own position, at time t (default
    the state's, `frame_time`: `params` are the scene's, between steps): what a frame's
    density and checks count of the bodies."""
    dtype = state.position.dtype
    t = frame_time(params, state, config) if t is None else t
    compiled = compiled_fields(config)
    poses = poses_at(params, t, config, dtype)
    normals, offsets = [], []
    for body, p in zip(config.bodies, poses):
        d, gradient = distance(body, _to_body(p, state.position), compiled=compiled)
        world_normal = gradient if p is None else p.direction_to_world(gradient)
        normals.append(world_normal)
        offsets.append(d - _dot(world_normal, state.position))
    return _with_density_planes(poses, state.position, config, normals, offsets)


def project_out(
    params,
    state,
    position,
    config,
    rounds: int = 2,
    reach: Reach | None = None,
    poses: StepPoses | None = None,
):
    """Dynamic positions at the step's end moved out of every body along ∇D to `margin`
    (the true fields at the pose at t + dt, `rounds` times: a concave corner's second face
    may need a second push). The iterations kept them on their planes' side; where a
    surface is sharp (a hole's rim, an edge) the plane and the field part, and this closes
    the gap.

    A gated body's field is read only where a push can come of it: in the first round
    where `reach`'s floor is under the margin, later where the particle moved since the
    body's last read (elsewhere the push is 0, as a read would find). `poses`: the step's
    (`step_poses`), computed here if not given."""
    margin = body_margin(config)
    compiled = compiled_fields(config)
    if fused_push(config):
        body = config.bodies[0]
        point = d = slope = slack = None
        if reach is not None and gated(body, config):
            point, d, slope, slack = reach.bounds(0, config.spacing)
        return _compiled_push(body, margin, rounds, slope, slack, position, state.dynamic, point, d)
    after = (step_poses(params, state, config, position.dtype) if poses is None else poses).after
    dynamic = state.dynamic[:, None]
    moved_since = [None] * len(config.bodies)  # since each body's last read
    for round_ in range(rounds):
        for b, body in enumerate(config.bodies):
            p = after[b]
            x = _to_body(p, position)
            active = None
            if gated(body, config):
                if round_ > 0:
                    active = moved_since[b]
                elif reach is not None:
                    active = reach.floor(b, x, config.spacing) < margin
            d, gradient = distance(body, x, compiled=compiled, active=active)
            normal = gradient if p is None else p.direction_to_world(gradient)
            push = jnp.maximum(margin - d, 0.0)
            position = jnp.where(dynamic, position + push[:, None] * normal, position)
            pushed = jax.lax.stop_gradient(push > 0) & state.dynamic
            moved_since[b] = pushed
            moved_since = [
                m if c == b or m is None else m | pushed for c, m in enumerate(moved_since)
            ]
    return position


def fused_push(config) -> bool:
    """Whether `project_out` runs as one compiled call: one mesh body, read by compiled
    code, that never moves (its frame the world's)."""
    return (
        compiled_fields(config)
        and len(config.bodies) == 1
        and config.bodies[0].shape == "mesh"
        and config.bodies[0].motion < 0
    )


def _pure_push(body: Body, margin, rounds, slope, slack, position, dynamic, point, d):
    """`project_out` of one body that never moves, every point read (the floors, D ≥ d −
    slope·|x − point| − slack, only skip reads that push nothing): what the compiled push
    computes."""
    del slope, slack, point, d
    for _ in range(rounds):
        d, gradient = distance(body, position)
        push = jnp.maximum(margin - d, 0.0)
        position = jnp.where(dynamic[:, None], position + push[:, None] * gradient, position)
    return position


def _compiled_push_call(body: Body, margin, rounds, slope, slack, position, dynamic, point, d):
    from jpbf import native

    reach = None if point is None else (point, d, slope, slack)
    return native.push_field(
        *_field_arrays(body.field, position.dtype),
        position,
        origin=body.field.origin,
        cell=body.field.cell,
        margin=margin,
        rounds=rounds,
        role=_trace_role(body),
        dynamic=dynamic,
        reach=reach,
    )


# Both rounds of the push out in one compiled call (one output for the velocity, XSPH and
# leak test to read, where XLA had copied the rounds' elementwise work into each of them);
# derivatives the pure-JAX rounds'.
_compiled_push = autodiff.with_pure_derivatives(_compiled_push_call, _pure_push, static=5)


def body_margin(config) -> float:
    """How far outside a body fluid is kept, m: half a spacing (the first lattice layer)."""
    return 0.5 * config.spacing


def planar_fraction(d, config):
    """φ(d) and φ'(d) of planes at distances d [...] (clamped at 0): the rest lattice beyond
    a plane as a fraction of ρ0, `walls.wall_fraction`'s one-wall term."""
    from jpbf.physics import walls

    table = walls.wall_table(config.dim, config.spacing, config.kernel_radius)
    d = jnp.maximum(d, 0.0)
    q2 = jnp.asarray([q for q, _ in table.plane_terms[0]], d.dtype)
    weight = table.scale * jnp.asarray([m for _, m in table.plane_terms[0]], d.dtype)
    z = d[..., None, None] + jnp.asarray(table.offsets, d.dtype)[:, None]  # [..., R, 1]
    u = jnp.maximum(table.h * table.h - q2 - z * z, 0.0)  # [..., R, Q]
    phi = jnp.sum(weight * u * u * u, axis=(-2, -1))
    slope = jnp.sum(-6.0 * weight * u * u * z, axis=(-2, -1))
    return phi, slope


def boundary_terms(position, planes: Planes, config, wall=None):
    """(φ, ∇φ) of the walls (`wall`, or None) plus the bodies' density planes at
    `position`: each body its own, summed (two bodies meeting in a concave corner both
    count)."""
    counted = np.asarray([r & DENSITY != 0 for r in plane_roles(config)])
    phi, slope = planar_fraction(planes.distance(position), config)  # [N, P]
    phi = jnp.where(counted, phi, 0.0)
    slope = jnp.where(counted, slope, 0.0)
    grad = jnp.sum(slope[..., None] * planes.normal, axis=1)
    phi = jnp.sum(phi, axis=1)
    if wall is None:
        return phi, grad
    return wall[0] + phi, wall[1] + grad


def collide(position, planes: Planes, config, dynamic=None):
    """Dynamic positions moved along each body's plane's normal in turn to `body_margin` on
    its side."""
    moved = position
    margin = body_margin(config)
    for b, role in enumerate(plane_roles(config)):
        if not role & COLLIDE:
            continue
        normal = planes.normal[:, b]
        gap = _dot(normal, moved) + planes.offset[:, b]
        moved = moved + jnp.maximum(margin - gap, 0.0)[:, None] * normal
    if dynamic is None or not config.has_static:
        return moved
    return jnp.where(dynamic[:, None], moved, position)


# ----------------------------------------------------------------------------- friction


def body_velocity(params, position, before: Pose | None, after: Pose | None):
    """[N, dim] the velocity of a body where each particle is, over the step from its pose
    `before` to `after` (None for a body that never moves)."""
    if after is None:
        return None
    return (position - before.to_world(after.to_body(position))) / params.dt


def _tangential(v, normal):
    return v - _dot(v, normal, keepdims=True) * normal


def friction_change(params, state, position, velocity, planes, config, poses=None):
    """Δv [N, dim] of the boundary friction (module docstring) of the bodies' planes (None:
    no bodies) and the domain's walls, each boundary b taking a share of the tangential
    velocity u relative to it (at most all of it: a wall cannot reverse the flow), by
    `Config.friction_law` with the coefficient `Params.friction`:

    * "viscous": min(1, ν_b dt/h² φ_b), ν_b in m²/s: a viscous stress across the kernel's
      layer;
    * "drag": min(1, C_f dt |u| |φ_b'| / Φ), C_f dimensionless: a wall shear stress
      τ = ρ C_f |u| u shared among the layers by the boundary's density gradient, Φ = s Σ_k
      |φ_b'((k + ½) s)| (`wall_layers`), so that on the rest lattice the layers' forces add
      up to τ per unit area whatever the spacing.

    `poses`: the step's (`step_poses`), computed here if not given.
    """
    drag = config.friction_law == "drag"
    change = jnp.zeros_like(velocity)

    def taken(phi, slope, u):
        if drag:
            square = jnp.sum(u * u, axis=1)
            moving = square > 0  # (√ has no derivative at 0)
            speed = jnp.where(moving, jnp.sqrt(jnp.where(moving, square, 1.0)), 0.0)
            rate = params.friction * params.dt * speed * jnp.abs(slope) / wall_layers(config)
        else:
            rate = params.friction * params.dt / config.kernel_radius**2 * phi
        return jnp.minimum(rate, 1.0)[:, None] * u

    if planes is not None:
        phi, slope = planar_fraction(planes.distance(position), config)  # [N, P]
        poses = step_poses(params, state, config, position.dtype) if poses is None else poses
        for b, density in enumerate(density_plane_of(config)):
            wall = body_velocity(params, position, poses.before[b], poses.after[b])
            relative = velocity if wall is None else velocity - wall
            u = _tangential(relative, planes.normal[:, b])
            change = change - taken(phi[:, density], slope[:, density], u)
    if config.walls == "boundary":
        lo = jnp.asarray(config.domain_min, position.dtype)
        hi = jnp.asarray(config.domain_max, position.dtype)
        for axis in range(config.dim):
            normal = jnp.zeros((config.dim,), position.dtype).at[axis].set(1.0)
            for gap in (position[:, axis] - lo[axis], hi[axis] - position[:, axis]):
                phi, slope = planar_fraction(gap, config)
                change = change - taken(phi, slope, _tangential(velocity, normal))
    return change


def wall_layers(config) -> float:
    """Φ = s Σ_k |φ'((k + ½) s)| of a wall (float64): the sum of its density gradient over the
    rest lattice's layers, which the drag law divides its stress by."""
    _, slope = _planar_slope_at_layers(config.dim, config.spacing, config.kernel_radius)
    return float(config.spacing * np.sum(np.abs(slope)))


@functools.lru_cache(maxsize=16)
def _planar_slope_at_layers(dim: int, spacing: float, h: float):
    from jpbf.physics import walls

    table = walls.wall_table(dim, spacing, h)
    d = (np.arange(int(np.ceil(h / spacing)) + 1) + 0.5) * spacing
    q2 = np.asarray([q for q, _ in table.plane_terms[0]])
    m = np.asarray([c for _, c in table.plane_terms[0]])
    z = d[:, None, None] + np.asarray(table.offsets)[:, None]
    u = np.maximum(h * h - q2 - z * z, 0.0)
    return d, np.sum(-6.0 * table.scale * m * u * u * z, axis=(1, 2))


# ----------------------------------------------------------------------------- leaks


# Sphere-tracing steps of the leak count's crossing test (a grazing move converges slowest).
LEAK_TRACE_STEPS = 8


def _reaches_surface(body: Body, start, end, tolerance, compiled=False):
    """[N] bool: sphere tracing from `start` toward `end` (margin 0) comes within
    `tolerance` of the body's surface, or into it."""
    point, d, _ = trace(body, start, end, 0.0, steps=LEAK_TRACE_STEPS, compiled=compiled)
    return d <= tolerance


def leak_mask(params, state, new_position, config, reach: Reach | None = None, poses=None):
    """[N] bool: fluid particles that end a step inside a body (D < 0) or whose move passes
    through one (a crossing test: a particle can jump a body thinner than its step and end
    outside it). The move is taken as straight in the body's frame, from its pose at t to
    its pose at t + dt. Only moves that can reach a surface (D(a) + D(b) ≤ |b − a|, D being
    1-Lipschitz) are traced, and not at all in a step where there is none. A gated body
    with `reach` tests only the moves whose floors (`Reach.floor`, at both ends) leave a
    leak possible. `poses`: the step's (`step_poses`), computed here if not given."""
    poses = step_poses(params, state, config, new_position.dtype) if poses is None else poses
    tolerance = 1e-3 * config.spacing
    compiled = compiled_fields(config)
    leaked = jnp.zeros(new_position.shape[0], bool)
    for b, body in enumerate(config.bodies):
        before = _to_body(poses.before[b], state.position)
        after = _to_body(poses.after[b], new_position)
        if compiled and body.field is not None:  # the same test in one compiled call
            floors = None
            if reach is not None and gated(body, config):
                floors = reach.bounds(b, config.spacing)  # applied in the call
            leaked = leaked | _compiled_leaks(body, before, after, tolerance, state.dynamic, floors)
            continue
        d_before, _ = distance(body, before, gradient=False, compiled=compiled)
        d_after, _ = distance(body, after, gradient=False, compiled=compiled)
        length = _norm(after - before)
        candidate = state.dynamic & (d_before + d_after <= length + tolerance)
        through = jax.lax.cond(
            autodiff.any_in_batch(candidate),
            lambda: candidate & _reaches_surface(body, before, after, tolerance, compiled),
            lambda: jnp.zeros_like(candidate),
        )
        leaked = leaked | (d_after < 0) | through
    return jax.lax.stop_gradient(leaked & state.dynamic)


def _compiled_leaks(body: Body, before, after, tolerance, active=None, floors=None):
    """`leak_mask`'s test of one mesh body in compiled code (fields.cc's LeakAll): [N] bool,
    False where `active` (None: all) is not, and where `floors` (`Reach.bounds`, or None)
    leave no leak possible: the floors at both ends of a move, D(b) ≥ f_b and D(a) ≥ f_a,
    with f_b ≥ 0 and f_a + f_b > |b − a| + tolerance."""
    from jpbf import native

    field = body.field
    return native.leak_field(
        *_field_arrays(field, before.dtype),
        before,
        after,
        origin=field.origin,
        cell=field.cell,
        tolerance=tolerance,
        steps=LEAK_TRACE_STEPS,
        role=_trace_role(body),
        active=active,
        reach=floors,
    ).astype(bool)


def inside_count(params, state, config, t=None):
    """Fluid particles of a state inside any body (D < 0) at time t (default its step's)."""
    t = step_time(params, state) if t is None else t
    compiled = compiled_fields(config)
    inside = jnp.zeros(state.position.shape[0], bool)
    for body, p in zip(config.bodies, poses_at(params, t, config, state.position.dtype)):
        x = _to_body(p, state.position)
        inside = inside | (distance(body, x, gradient=False, compiled=compiled)[0] < 0)
    return jnp.sum(inside & state.dynamic)


def field_digest(*parts) -> str:
    """A digest of arrays and numbers (a mesh's triangles and its grid), for caching."""
    h = hashlib.sha256()
    for part in parts:
        h.update(
            np.ascontiguousarray(part).tobytes()
            if isinstance(part, np.ndarray)
            else repr(part).encode()
        )
    return h.hexdigest()[:32]
