"""Parameter identification with SciPy's L-BFGS-B fed by `jax.value_and_grad` (no optax).

Positive parameters (everything but gravity) are optimised in log space, so a step can never
make them negative and relative changes are what the optimiser sees.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jpbf.state import Params

SIGNED = {"gravity"}  # every other Params field is positive


@dataclasses.dataclass
class FitResult:
    values: dict  # name -> fitted value (float or list)
    params: Params
    loss_history: list
    grad_norm_history: list
    success: bool
    message: str
    evaluations: int


def _flatten(params: Params, names):
    parts, shapes = [], []
    for name in names:
        value = np.atleast_1d(np.asarray(getattr(params, name), float))
        if name not in SIGNED:
            if np.any(value <= 0):
                raise ValueError(f"{name} must be positive to be fitted in log space, got {value}")
            value = np.log(value)
        parts.append(value)
        shapes.append(np.shape(getattr(params, name)))
    return np.concatenate(parts), shapes


def _unflatten(x, params: Params, names, shapes):
    changes, i = {}, 0
    for name, shape in zip(names, shapes):
        size = int(np.prod(shape)) if shape else 1
        piece = x[i : i + size]
        i += size
        value = piece if name in SIGNED else jnp.exp(piece)
        changes[name] = value.reshape(shape)
    return params.replace(**changes)


def fit(
    loss: Callable[[Params], jax.Array],
    initial: Params,
    names: list[str],
    bounds: dict | None = None,
    max_iterations: int = 50,
    tolerance: float = 1e-10,
    report: Callable[[int, float, dict, float], None] | None = None,
) -> FitResult:
    """Minimise `loss(params)` over the Params fields `names`, starting at `initial`.

    `bounds` maps a name to (low, high) in the parameter's own units (None for open).
    `report(iteration, loss, values, grad_norm)` is called after each L-BFGS-B iteration.
    """
    from scipy.optimize import minimize

    x0, shapes = _flatten(initial, names)
    dtype = jnp.result_type(initial.dt)

    @jax.jit
    def value_and_grad(x):
        return jax.value_and_grad(lambda y: loss(_unflatten(y, initial, names, shapes)))(x)

    box = []
    for name, shape in zip(names, shapes):
        low, high = (bounds or {}).get(name, (None, None))
        if name not in SIGNED:
            low = None if low is None else np.log(low)
            high = None if high is None else np.log(high)
        box += [(low, high)] * (int(np.prod(shape)) if shape else 1)

    history, grad_norms, evaluations = [], [], [0]
    last = {}

    def fun(x):
        value, grad = value_and_grad(jnp.asarray(x, dtype))
        evaluations[0] += 1
        value, grad = float(value), np.asarray(grad, float)
        if not np.isfinite(value) or not np.all(np.isfinite(grad)):
            raise FloatingPointError(f"loss or gradient not finite at {dict(zip(names, x))}")
        last.update(value=value, grad_norm=float(np.linalg.norm(grad)))
        return value, grad

    def values_of(x):
        p = _unflatten(jnp.asarray(x, dtype), initial, names, shapes)
        return {n: np.asarray(getattr(p, n)).tolist() for n in names}

    def callback(x):
        history.append(last["value"])
        grad_norms.append(last["grad_norm"])
        if report is not None:
            report(len(history), last["value"], values_of(x), last["grad_norm"])

    result = minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=box, callback=callback,
                      options={"maxiter": max_iterations, "ftol": tolerance, "gtol": tolerance})
    fitted = _unflatten(jnp.asarray(result.x, dtype), initial, names, shapes)
    return FitResult(
        values=values_of(result.x),
        params=fitted,
        loss_history=history,
        grad_norm_history=grad_norms,
        success=bool(result.success),
        message=str(result.message),
        evaluations=evaluations[0],
    )


# ----------------------------------------------------------------------------- jpbf fit

# Scene keys that name a Params field.
SCENE_KEYS = {
    "solver.dt": "dt", "solver.relaxation": "relaxation", "physics.gravity": "gravity",
    "physics.rest_density": "rest_density", "physics.scorr_k": "scorr_k",
    "physics.scorr_n": "scorr_n", "physics.scorr_dq": "scorr_dq",
    "physics.vorticity": "vorticity", "physics.viscosity": "viscosity",
}
LOSSES = ("positions", "occupancy", "height", "front")


def fit_trajectory(target_path, scene, keys, loss_name="positions", steps=None, max_iterations=30,
                   report=None):
    """Fit the scene keys `keys` so that the scene's rollout, started from the target's first
    frame, matches the target's saved frames (any jpbf trajectory). Returns (FitResult, info)."""
    import difflib

    from jpbf import losses as L
    from jpbf import scene as scene_mod
    from jpbf.io import Trajectory
    from jpbf.neighbors import overflowed
    from jpbf.rollout import simulator_for
    from jpbf.scene import SceneError

    for key in keys:
        if key not in SCENE_KEYS:
            close = difflib.get_close_matches(key, list(SCENE_KEYS), n=1, cutoff=0.0)
            raise SceneError(f"cannot fit '{key}' (did you mean '{close[0]}'?); fittable: {', '.join(SCENE_KEYS)}")
        section, name = key.split(".")
        value = scene.data[section][name]
        if SCENE_KEYS[key] not in SIGNED and value <= 0:
            raise SceneError(f"{key} is {value} in the scene: give a positive starting value with --set {key}=...")
    if loss_name not in LOSSES:
        raise SceneError(f"unknown loss '{loss_name}'; choose one of {', '.join(LOSSES)}")
    with Trajectory(target_path) as traj:
        steps_saved = traj.series("step")
        target = traj.series("position")
        velocity0 = traj.series("velocity")[0]
        static, mass = traj.static, traj.mass
        precision = traj.attrs["precision"]
    every = int(steps_saved[1] - steps_saved[0]) if len(steps_saved) > 1 else 0
    if every <= 0 or np.any(np.diff(steps_saved) != every):
        raise SceneError(f"'{target_path}' needs at least two frames saved at a fixed interval")
    frames = len(steps_saved) - 1 if steps is None else min(len(steps_saved) - 1, max(1, steps // every))
    built = scene_mod.build(scene, dtype=precision)
    if built.state.n_particles != len(static) or not np.array_equal(np.asarray(built.state.static), static):
        raise SceneError(f"scene and '{target_path}' differ in their particles ({built.state.n_particles} "
                         f"against {len(static)}); fit with the scene the target was made from")
    sim = simulator_for(built.config)
    dtype = built.config.jnp_dtype
    state = dataclasses.replace(built.state, position=jnp.asarray(target[0], dtype),
                                velocity=jnp.asarray(velocity0, dtype), mass=jnp.asarray(mass, dtype))
    neighbors = sim.allocate_for(built.params, state, frames * every)
    observed = jnp.asarray(target[1 : frames + 1], dtype)
    lo, hi = np.asarray(built.config.domain_min), np.asarray(built.config.domain_max)
    h = built.config.kernel_radius
    cells = tuple(int(max(2, round((hi[d] - lo[d]) / h))) for d in range(built.config.dim))
    up = int(np.argmax(np.abs(np.asarray(built.params.gravity)))) if np.any(np.asarray(built.params.gravity)) else 1

    def frame_loss(x, y):
        if loss_name == "positions":
            return L.position_loss(x, y, state.static) / h**2
        if loss_name == "occupancy":
            return L.occupancy_loss(x, y, state.static, lo, hi, cells, h)
        if loss_name == "height":
            columns = tuple(c for d, c in enumerate(cells) if d != up)
            return L.height_field_loss(x, y, state.static, lo, hi, columns, h, up) / h**2
        return L.surge_front_loss(x, y, state.static, axis=0) / h**2

    def loss(params):
        positions, _ = sim.trajectory(params, state, neighbors, frames, every)
        return jnp.mean(jax.vmap(frame_loss)(positions, observed))

    names = [SCENE_KEYS[k] for k in keys]
    result = fit(loss, built.params, names, max_iterations=max_iterations, report=report)
    _, final_neighbors = jax.jit(lambda p: sim.trajectory(p, state, neighbors, frames, every))(result.params)
    info = {"frames": frames, "steps": frames * every, "loss": loss_name,
            "neighbors_overflowed": bool(overflowed(final_neighbors))}
    return result, info
