"""Static groups on a prescribed rigid motion (`[[motion]]` in a scene): moving containers,
paddles, a tilted bottle.

Each moving group g has keys (t_k, T_k, θ_k): a translation T_k relative to where the group
was seeded and a rotation θ_k about the group's pivot p, a point given where the group was
seeded (Euler degrees about the fixed x, then y, then z axes in 3D, as `[[mesh]]` rotations;
one angle about z in 2D). Between keys the translation is interpolated linearly and the
rotation by slerp, along the shorter arc (in 2D: the angle linearly, so a 270° step turns
270°); before the first key and after the last the motion holds. A particle seeded at x⁰ is
at

    x(t) = p + T(t) + R(t) (x⁰ − p).

so the group turns about p + T(t). At t = 0 the group is placed at its first key's pose
(a placement: the fluid was seeded around the group as seeded, so a first key away from rest
can overlap it). Each step places the group's particles at x(t + dt) before the neighbour
search and the constraint iterations (static particles never move in them), so the fluid
meets the wall where it will be, and gives them the velocity (x(t + dt) − x(t))/dt. XSPH and
vorticity still leave static neighbours out: the walls stay frictionless. A group that an
event unlocks is fluid from then on and no longer moved; a disabled group keeps following
its motion (it stays static, out of every sum).

The keys live in `Params` (`motion_times` [G, K], `motion_translation` [G, K, dim],
`motion_rotation` [G, K, 3 or 1] in degrees, `motion_pivot` [G, dim]), so `jax.grad`
reaches every key value and the pivot; a group's placement is a motion with one key. Groups
with fewer keys than the most are padded with copies of their last key at t = ∞ (so the last
real key, and its gradient, holds to the end). The
particles' group (−1: none) and seeded positions are `State.motion_group` and
`State.motion_origin`. A scene without `[[motion]]` has none of these and compiles as before.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jpbf.physics.state import step_time


def euler_quaternion(degrees):
    """Unit quaternions (w, x, y, z) [..., 4] of extrinsic x-y-z Euler angles [..., 3] in
    degrees: the rotation Rz Ry Rx of `scene.meshes.transform_matrix`."""
    half = jnp.deg2rad(degrees) / 2
    c, s = jnp.cos(half), jnp.sin(half)
    cx, cy, cz = c[..., 0], c[..., 1], c[..., 2]
    sx, sy, sz = s[..., 0], s[..., 1], s[..., 2]
    # q = qz qy qx
    return jnp.stack(
        [
            cz * cy * cx + sz * sy * sx,
            cz * cy * sx - sz * sy * cx,
            cz * sy * cx + sz * cy * sx,
            sz * cy * cx - cz * sy * sx,
        ],
        axis=-1,
    )


def quaternion_matrix(q):
    """Rotation matrices [..., 3, 3] of unit quaternions (w, x, y, z) [..., 4]."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def slerp(q0, q1, s):
    """Spherical interpolation between unit quaternions along the shorter arc, s in [0, 1]
    (a key-to-key turn of more than 180° goes the other way round: split it with a key).
    Nearly equal keys (half-angle below 10⁻⁴ rad) are interpolated linearly and renormalised,
    which there equals slerp to rounding and keeps the derivative finite."""
    dot = jnp.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = jnp.where(dot < 0, -q1, q1)
    # The half-angle between them from chord lengths: exact for small angles in float32,
    # where arccos of a dot product that rounds to 1 would give 0 and slerp 0/0.
    apart = jnp.sum((q1 - q0) ** 2, axis=-1, keepdims=True)
    close = apart < 1e-8  # half-angle below 10⁻⁴ rad
    # The square root's derivative at 0 is infinite: take it of 1 where the keys coincide.
    chord = jnp.sqrt(jnp.where(close, 1.0, apart))
    angle = 2 * jnp.arctan2(chord, jnp.linalg.norm(q1 + q0, axis=-1, keepdims=True))
    sin = jnp.sin(angle)
    arc = (jnp.sin((1 - s) * angle) * q0 + jnp.sin(s * angle) * q1) / sin
    line = (1 - s) * q0 + s * q1
    line = line / jnp.linalg.norm(line, axis=-1, keepdims=True)
    return jnp.where(close, line, arc)


def _segment(times, t):
    """(index of the key segment [t_k, t_k+1] holding t, fraction s in [0, 1]) for one
    group's key times [K]; before the first key s = 0, after the last s = 1."""
    k = times.shape[0]
    if k == 1:
        return jnp.asarray(0), jnp.zeros((), times.dtype)
    segment = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, k - 2)
    t0, t1 = times[segment], times[segment + 1]
    return segment, jnp.clip((t - t0) / (t1 - t0), 0.0, 1.0)


def pose(times, translation, rotation, t):
    """One group's (rotation matrix [dim, dim], translation [dim]) at time t, from its key
    times [K], translations [K, dim] and rotations [K, 3] (3D) or [K, 1] (2D), degrees."""
    segment, s = _segment(times, t)
    dim = translation.shape[-1]
    if times.shape[0] == 1:
        move, angles = translation[0], rotation[0]
        if dim == 3:
            return quaternion_matrix(euler_quaternion(angles)), move
        return _planar(angles[0]), move
    move = (1 - s) * translation[segment] + s * translation[segment + 1]
    if dim == 3:
        q = slerp(euler_quaternion(rotation[segment]), euler_quaternion(rotation[segment + 1]), s)
        return quaternion_matrix(q), move
    angle = (1 - s) * rotation[segment, 0] + s * rotation[segment + 1, 0]
    return _planar(angle), move


def _planar(degrees):
    a = jnp.deg2rad(degrees)
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def positions(params, state, t):
    """Where every moving group puts its particles at time t: [N, dim] (a particle of no
    moving group gets its seeded position)."""
    rotations, moves = jax.vmap(pose, in_axes=(0, 0, 0, None))(
        params.motion_times, params.motion_translation, params.motion_rotation, t
    )  # [G, dim, dim], [G, dim]
    group = jnp.maximum(state.motion_group, 0)
    pivot = params.motion_pivot[group]
    relative = state.motion_origin - pivot
    turned = jnp.einsum("nij,nj->ni", rotations[group], relative)
    return pivot + moves[group] + turned


def moving(state):
    """[N] bool: the particles a motion places this step (static members of a moving group;
    a group unlocked by an event is fluid and moves on its own)."""
    return (state.motion_group >= 0) & state.static


def place(params, state, position, velocity, config):
    """The step's x* and velocity with every moving group's particles at x(t + dt) and with
    velocity (x(t + dt) − x(t))/dt, t = step·dt (identity without `[[motion]]`)."""
    if not getattr(config, "motion", False):
        return position, velocity
    t = step_time(params, state)
    here, there = positions(params, state, t), positions(params, state, t + params.dt)
    mask = moving(state)[:, None]
    position = jnp.where(mask, there.astype(position.dtype), position)
    velocity = jnp.where(mask, ((there - here) / params.dt).astype(velocity.dtype), velocity)
    return position, velocity
