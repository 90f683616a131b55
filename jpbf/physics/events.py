"""Scene events and gravity over time, as data inside one compiled rollout.

Events (`[[events]]` in a scene: time t, action, group) change which particles are static and
which take part at all:

  unlock   the group's static particles become fluid from then on (the mass they get is the
           fluid's lattice mass, so an unlocked shell has the fluid's rest density);
  disable  the group leaves the physics: its particles are held where they are (a moving
           group keeps following its motion), carry zero
           mass (so no density, constraint, s_corr, viscosity or vorticity term sees them) and
           are static (so they have no constraint of their own);
  enable   brings a disabled group back, with the mass and static flag it would have had.

Nothing is compiled per event: the schedule is a pytree of arrays (`Schedule`, carried in
`State.schedule`) and each step evaluates it at its own step count, `State.step`. The
particles' current static flags and masses are a pure function of (schedule, step), so a run
resumed from any frame reproduces them. Events fire at the first step whose start time is at
or after t (t rounded to a whole step).

Gravity keyframes (`[[gravity_keys]]`: t, value) make gravity a function of time: between
two keys the magnitude is interpolated linearly and the direction turns at a constant rate
(spherical interpolation; where either key is zero, or the two are opposite, the vectors are
interpolated component-wise); before the first key and after the last, gravity holds. The
key values live in `Params.gravity_values` (times in `Params.gravity_times`), so `jax.grad`
reaches them.

A scene without events or keyframes builds a State without `step`/`schedule`, Params without
keys and a Config with both flags off: its step compiles exactly as before.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from jpbf.physics.state import step_time

ACTIONS = ("unlock", "enable", "disable")
UNLOCK, ENABLE, DISABLE = range(3)


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class Schedule:
    """Scene events as arrays (E events, N particles).

    Attributes:
      group: [N] int32, each particle's group (index into the scene's group names).
      base_static: [N] bool, static flags before any event.
      base_mass: [N] masses before any event, kg.
      fluid_mass: [] the mass an unlocked particle gets, kg.
      event_step: [E] int32, the first step (counted in solver steps) the event applies to.
      event_action: [E] int32, UNLOCK, ENABLE or DISABLE.
      event_group: [E] int32, the group it acts on.
    """

    group: jax.Array
    base_static: jax.Array
    base_mass: jax.Array
    fluid_mass: jax.Array
    event_step: jax.Array
    event_action: jax.Array
    event_group: jax.Array


def flags_at(schedule: Schedule, step):
    """(static, active, mass) of every particle at `step`: events applied in order."""
    static = schedule.base_static
    active = jnp.ones_like(static)
    mass = schedule.base_mass
    unlocked = jnp.zeros_like(static)
    for e in range(schedule.event_step.shape[0]):
        hit = (step >= schedule.event_step[e]) & (schedule.group == schedule.event_group[e])
        action = schedule.event_action[e]
        unlocked = unlocked | (hit & (action == UNLOCK))
        active = jnp.where(hit & (action == DISABLE), False, active)
        active = jnp.where(hit & (action == ENABLE), True, active)
    static = static & ~unlocked
    mass = jnp.where(unlocked & schedule.base_static, schedule.fluid_mass, mass)
    return static, active, mass


def current(state, config):
    """The state with its static flags and masses as the schedule says for its step."""
    if not config_flag(config, "events") or state.schedule is None:
        return state
    static, active, mass = flags_at(state.schedule, state.step)
    return dataclasses.replace(
        state, static=static | ~active, mass=jnp.where(active, mass, 0.0).astype(state.mass.dtype)
    )


def unlock_all(state, fluid_mass):
    """Every static particle unlocked from now on, as an `unlock` event unlocks a group: it
    becomes fluid, with the fluid's mass. With a schedule the unlock goes into it (its base
    flags), so the schedule, which sets the flags every step, keeps it, and later `disable`
    events still hold their groups. Same shapes and dtypes: nothing recompiles."""
    if state.schedule is None:
        mass = jnp.where(state.static, jnp.asarray(fluid_mass, state.mass.dtype), state.mass)
        return dataclasses.replace(state, static=jnp.zeros_like(state.static), mass=mass)
    old = state.schedule
    schedule = dataclasses.replace(
        old,
        base_static=jnp.zeros_like(old.base_static),
        base_mass=jnp.where(old.base_static, old.fluid_mass, old.base_mass).astype(
            old.base_mass.dtype
        ),
    )
    static, active, mass = flags_at(schedule, state.step)
    return dataclasses.replace(
        state,
        schedule=schedule,
        static=static | ~active,
        mass=jnp.where(active, mass, 0.0).astype(state.mass.dtype),
    )


def config_flag(config, name: str) -> bool:
    return bool(getattr(config, name, False))


def advance(state, position, velocity):
    """The state after a step: new position and velocity, one more step counted."""
    from jpbf.physics.state import State

    if (
        state.step is None
        and state.schedule is None
        and state.motion_group is None
        and state.leaks is None
    ):
        return State(position=position, velocity=velocity, mass=state.mass, static=state.static)
    step = None if state.step is None else state.step + 1
    return dataclasses.replace(state, position=position, velocity=velocity, step=step)


def resumed(state, position, velocity, step: int, config):
    """A built state moved to a stored frame (for `jpbf run --resume`)."""
    import numpy as np

    position, velocity = jnp.asarray(position), jnp.asarray(velocity)
    if state.step is None:
        return dataclasses.replace(state, position=position, velocity=velocity)
    substeps = int(getattr(config, "substeps", 1) or 1)
    stepped = dataclasses.replace(
        state, position=position, velocity=velocity, step=jnp.asarray(np.int32(step * substeps))
    )
    return current(stepped, config)


# ----------------------------------------------------------------------------- gravity


def _norm(v, tiny):
    sq = jnp.sum(v * v, axis=-1)
    safe = sq > tiny * tiny
    return jnp.where(safe, jnp.sqrt(jnp.where(safe, sq, 1.0)), 0.0), safe


def interpolate_gravity(times, values, t):
    """Gravity at time t from keys (times [K], values [K, dim]); see the module docstring."""
    k = times.shape[0]
    if k == 1:
        return values[0]
    segment = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, k - 2)
    t0, t1 = times[segment], times[segment + 1]
    s = jnp.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    g0, g1 = values[segment], values[segment + 1]
    tiny = 1e-12
    m0, ok0 = _norm(g0, tiny)
    m1, ok1 = _norm(g1, tiny)
    u0 = g0 / jnp.where(ok0, m0, 1.0)
    u1 = g1 / jnp.where(ok1, m1, 1.0)
    cos = jnp.sum(u0 * u1)
    perp = u1 - cos * u0  # in the plane of u0 and u1, orthogonal to u0
    sin, ok_perp = _norm(perp, 1e-6)
    angle = jnp.arctan2(sin, cos)
    e = perp / jnp.where(ok_perp, sin, 1.0)
    direction = jnp.cos(s * angle) * u0 + jnp.sin(s * angle) * e
    turning = direction * ((1.0 - s) * m0 + s * m1)
    # Parallel keys (no plane to turn in) are exactly the linear case; zero or opposite keys
    # have no defined turn: component-wise there too.
    linear = (1.0 - s) * g0 + s * g1
    use_turn = ok0 & ok1 & ok_perp
    return jnp.where(use_turn, turning, linear)


def gravity(params, state, config):
    """Gravity for a step that starts at `state`: the keyframes at t = step·dt, or the
    constant `params.gravity`."""
    if not config_flag(config, "gravity_keys"):
        return params.gravity
    t = step_time(params, state)

    def keyed():
        return interpolate_gravity(params.gravity_times, params.gravity_values, t)

    # One vector a step, computed apart (XLA fuses nothing across a conditional; CPU XLA drops
    # optimization barriers before fusing): fused into the per-particle work after it, the
    # keys' slerp, an atan2, a cos and a sin, ran for every particle's every component.
    return jax.lax.cond(t >= 0, keyed, lambda: jnp.zeros_like(params.gravity_values[0]))


# ----------------------------------------------------------------------------- host side


def static_at(static, groups: dict, events: list, time: float, dt: float):
    """Host-side (NumPy) flags of a stored trajectory at `time`: (static, active).

    `groups` maps names to [N] masks, `events` are the scene's resolved `[[events]]`.
    """
    import numpy as np

    static = np.asarray(static, bool).copy()
    active = np.ones_like(static)
    unlocked = np.zeros_like(static)
    for event in events:
        if time + 1e-9 < event_step(event["t"], dt) * dt:
            continue
        mask = np.asarray(groups.get(event["group"], np.zeros_like(static)), bool)
        if event["action"] == "unlock":
            unlocked |= mask
        elif event["action"] == "disable":
            active &= ~mask
        else:
            active |= mask
    return static & ~unlocked, active


def event_step(t: float, dt: float) -> int:
    """The first step whose start time t_k = k·dt is at or after t."""
    import math

    return max(0, math.ceil(t / dt - 1e-6))
