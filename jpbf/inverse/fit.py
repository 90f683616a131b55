"""Parameter identification with SciPy's L-BFGS-B fed by `jax.value_and_grad` (no optax).

Positive parameters (everything but gravity) are optimised in log space, so a step can never
make them negative and relative changes are what the optimiser sees.

A gradient is only as good as the rollout behind it: a truncated neighbour list or a NaN
gives a wrong one without a sign. `checked_value_and_grad` returns flags for both with the
value, and `fit` never hands a flagged evaluation to the optimiser (it raises
`GradientError`; `fit_trajectory` repairs overflow by re-allocating and carrying on).

Long horizons: the gradient of a rollout loss grows roughly geometrically with the horizon
(measured in `experiments/identify.py`). `shooting_loss` cuts the observed frames into
windows, each rolled out from the observed state at its start (multiple shooting), all
windows in one `vmap`.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jpbf.errors import GradientError, SceneError, SimulationError  # noqa: F401 (re-exported)
from jpbf.inverse.losses import LOSSES  # noqa: F401 (the losses fit_trajectory compares)
from jpbf.physics.neighbors import overflowed
from jpbf.physics.state import Params, State
from jpbf.simulate.rollout import GROWTH, HEADROOM, stack

SIGNED = {"gravity"}  # every other Params field is positive


def checked_value_and_grad(loss, argnums=0):
    """`jax.value_and_grad` of `loss(...) -> (value, final_neighbors)`, with flags.

    Returns f(...) -> (value, grads, flags); `flags` holds JAX bools "overflowed" (any
    neighbour list in the final pytree overflowed: value and gradient are wrong) and
    "non_finite" (the value or any gradient entry is NaN/Inf). Works under jit and vmap;
    check the flags on the host with `raise_if_flagged`.
    """
    value_and_grad = jax.value_and_grad(loss, argnums=argnums, has_aux=True)

    def checked(*args):
        (value, neighbors), grads = value_and_grad(*args)
        finite = jnp.all(jnp.isfinite(value))
        for leaf in jax.tree_util.tree_leaves(grads):
            finite &= jnp.all(jnp.isfinite(leaf))
        return (
            value,
            grads,
            {
                "overflowed": jnp.asarray(False)
                if neighbors is None
                else jnp.any(overflowed(neighbors)),
                "non_finite": ~finite,
            },
        )

    return checked


def raise_if_flagged(flags, params=None, where: str = ""):
    """Raise `GradientError` if `flags` (from `checked_value_and_grad`) flag anything."""
    at = f" at {where}" if where else ""
    if bool(flags["overflowed"]):
        # First, as in the rollout: lost neighbours can themselves make the values blow up.
        also = " (and values were not finite)" if bool(flags["non_finite"]) else ""
        raise GradientError(
            "overflowed",
            params,
            f"neighbour list overflowed{at}{also}: the loss "
            "and its gradient lost neighbours; allocate larger lists (Simulator.allocate_for)",
        )
    if bool(flags["non_finite"]):
        raise GradientError("non_finite", params, f"loss or gradient not finite{at}")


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
    has_aux: bool = False,
) -> FitResult:
    """Minimise `loss(params)` over the Params fields `names`, starting at `initial`.

    `bounds` maps a name to (low, high) in the parameter's own units (None for open).
    `report(iteration, loss, values, grad_norm)` is called after each L-BFGS-B iteration.
    With `has_aux`, `loss` returns (value, final neighbour lists) and an evaluation whose lists
    overflowed raises `GradientError` (reason "overflowed"); a non-finite loss or gradient
    raises it in either case (reason "non_finite"), naming the values.
    """
    x0, shapes = _flatten(initial, names)

    def of_x(y):
        out = loss(_unflatten(y, initial, names, shapes))
        return out if has_aux else (out, None)

    checked = jax.jit(checked_value_and_grad(of_x))
    return minimize_flat(
        checked,
        x0,
        initial,
        names,
        box_of(names, shapes, bounds),
        max_iterations,
        tolerance,
        report,
    )


# Where a field stops meaning anything, whatever bounds a fit is given: s_corr divides by
# W(Δq h), which is 0 at Δq = 1 (the scene check's own limit).
PHYSICAL_LIMITS = {"scorr_dq": (None, 0.999)}


def within_limits(name: str, low, high) -> tuple:
    """(low, high) clipped to the field's `PHYSICAL_LIMITS` (None: unbounded); a box that
    lies wholly outside them is one error line."""
    floor, ceiling = PHYSICAL_LIMITS.get(name, (None, None))
    low = floor if low is None else low if floor is None else max(low, floor)
    high = ceiling if high is None else high if ceiling is None else min(high, ceiling)
    if low is not None and high is not None and not low < high:
        raise SceneError(
            f"bounds for {name} lie outside where it means anything ({floor} to {ceiling})"
        )
    return low, high


def box_of(names, shapes, bounds: dict | None) -> list:
    """L-BFGS-B's per-entry bounds in the flat coordinates (log for positive fields), each
    within the field's `PHYSICAL_LIMITS`."""
    box = []
    for name, shape in zip(names, shapes):
        low, high = (bounds or {}).get(name, (None, None))
        low, high = within_limits(name, low, high)
        if name not in SIGNED:
            low = None if low is None else np.log(low)
            high = None if high is None else np.log(high)
        box += [(low, high)] * (int(np.prod(shape)) if shape else 1)
    return box


def minimize_flat(
    checked,
    x0,
    initial: Params,
    names,
    box,
    max_iterations=50,
    tolerance=1e-10,
    report=None,
    scale: float = 1.0,
) -> FitResult:
    """L-BFGS-B on `checked(x) -> (value, grad, flags)` (`checked_value_and_grad` of a
    function of the flat coordinates, jitted), from `x0`; flagged evaluations raise
    `GradientError` carrying what was done before them.

    L-BFGS-B sees value/`scale`: its tolerances compare reductions with max(|f|, 1), so a
    loss far below 1 stops at once unless scaled (pass the loss at `x0`). The histories
    hold the loss itself."""
    from scipy.optimize import minimize

    _, shapes = _flatten(initial, names)
    dtype = jnp.result_type(initial.dt)
    history, grad_norms, evaluations = [], [], [0]
    last = {}

    def values_of(x):
        p = _unflatten(jnp.asarray(x, dtype), initial, names, shapes)
        return {n: np.asarray(getattr(p, n)).tolist() for n in names}

    def fun(x):
        value, grad, flags = checked(jnp.asarray(x, dtype))
        evaluations[0] += 1
        raise_if_flagged(
            flags,
            _unflatten(jnp.asarray(x, dtype), initial, names, shapes),
            where=str(values_of(x)),
        )
        value, grad = float(value), np.asarray(grad, float)
        last.update(value=value, grad_norm=float(np.linalg.norm(grad)))
        return value / scale, grad / scale

    accepted = [x0]

    def on_iteration(x):
        accepted[0] = np.array(x)
        history.append(last["value"])
        grad_norms.append(last["grad_norm"])
        if report is not None:
            report(len(history), last["value"], values_of(x), last["grad_norm"])

    try:
        result = minimize(
            fun,
            x0,
            jac=True,
            method="L-BFGS-B",
            bounds=box,
            callback=on_iteration,
            options={"maxiter": max_iterations, "ftol": tolerance, "gtol": tolerance},
        )
    except GradientError as err:
        # What was done before the flagged evaluation, so a caller can repair and carry on.
        err.last_accepted = _unflatten(jnp.asarray(accepted[0], dtype), initial, names, shapes)
        err.loss_history, err.grad_norm_history, err.evaluations = (
            history,
            grad_norms,
            evaluations[0],
        )
        raise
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
    "solver.dt": "dt",
    "solver.relaxation": "relaxation",
    "physics.gravity": "gravity",
    "physics.rest_density": "rest_density",
    "physics.scorr_k": "scorr_k",
    "physics.scorr_n": "scorr_n",
    "physics.scorr_dq": "scorr_dq",
    "physics.vorticity": "vorticity",
    "physics.viscosity": "viscosity",
}


def shooting_loss(sim, frame_loss, starts: State, neighbors, observed, every: int):
    """Multiple shooting: loss(params) -> (mean frame loss, final neighbour lists).

    `starts` is a State batched over windows (the observed state at each window's start),
    `neighbors` lists batched the same way (`allocate_windows`), `observed` [windows, W, N, dim]
    the positions to match after each of the W frames of `every` steps in each window. One
    window holding every frame is the plain rollout loss. Windows run in one `vmap`, so the
    gradient's memory grows with the number of windows and its size with W, not the horizon.
    """
    window = observed.shape[1]

    def loss(params):
        run = lambda s, n: sim.trajectory(params, s, n, window, every)  # noqa: E731
        positions, final = jax.vmap(run)(starts, neighbors)
        return jnp.mean(jax.vmap(jax.vmap(frame_loss))(positions, observed)), final

    return loss


def allocate_windows(sim, params, starts: list[State], steps: int, scale: float = HEADROOM):
    """Neighbour lists for each window start, all with the largest capacities any window's
    forward run needed, times `scale` (`Simulator.allocate_horizon`), stacked for
    `shooting_loss`'s vmap."""
    return sim.allocate_horizon(starts, sim.horizon_capacities(params, starts, steps), scale)


def check_keys(scene, keys) -> None:
    """Refuse, in one line, a key that cannot be fitted or starts at 0 in log space."""
    import difflib

    for key in keys:
        if key not in SCENE_KEYS:
            close = difflib.get_close_matches(key, list(SCENE_KEYS), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise SceneError(f"cannot fit '{key}'{hint}; fittable: {', '.join(SCENE_KEYS)}")
        section, name = key.split(".")
        value = scene.data[section][name]
        if SCENE_KEYS[key] not in SIGNED and value <= 0:
            raise SceneError(
                f"{key} is {value} in the scene: "
                f"give a positive starting value with --set {key}=..."
            )


def check_same_particles(built, static, target_path) -> None:
    """Refuse, in one line, a target trajectory made from another scene's particles."""
    if built.state.n_particles != len(static) or not np.array_equal(
        np.asarray(built.state.static), static
    ):
        raise SceneError(
            f"scene and '{target_path}' differ in their particles ({built.state.n_particles} "
            f"against {len(static)}); fit with the scene the target was made from"
        )


def fit_trajectory(
    target_path,
    scene,
    keys,
    loss_name="positions",
    steps=None,
    max_iterations=30,
    report=None,
    window=None,
):
    """Fit the scene keys `keys` so that the scene's rollout, started from the target's first
    frame, matches the target's saved frames (any jpbf trajectory). Returns (FitResult, info).

    `window` (frames): multiple shooting, each window of that many frames restarted from the
    target's stored positions and velocities at its start. Overflow during the fit is repaired
    (lists grown `rollout.GROWTH`×, the fit carried on from the last values) and counted in info.
    """
    from jpbf import scene as scene_mod
    from jpbf.inverse import losses as L
    from jpbf.io import Trajectory
    from jpbf.simulate.rollout import simulator_for

    check_keys(scene, keys)
    if loss_name not in LOSSES:
        raise SceneError(f"unknown loss '{loss_name}'; choose one of {', '.join(LOSSES)}")
    if window is not None and window < 1:
        raise SceneError(f"--window must be at least 1 frame, got {window}")
    with Trajectory(target_path) as traj:
        steps_saved = traj.series("step")
        target = traj.series("position")
        velocity = traj.series("velocity")
        static, mass = traj.static, traj.mass
        precision = traj.attrs["precision"]
    every = int(steps_saved[1] - steps_saved[0]) if len(steps_saved) > 1 else 0
    if every <= 0 or np.any(np.diff(steps_saved) != every):
        raise SceneError(f"'{target_path}' needs at least two frames saved at a fixed interval")
    frames = (
        len(steps_saved) - 1 if steps is None else min(len(steps_saved) - 1, max(1, steps // every))
    )
    window = frames if window is None else min(window, frames)
    windows = frames // window
    frames = windows * window  # a last partial window is left out (said in info)
    built = scene_mod.build(scene, dtype=precision)
    check_same_particles(built, static, target_path)
    sim = simulator_for(built.config)
    dtype = built.config.jnp_dtype
    starts = [
        dataclasses.replace(
            built.state,
            position=jnp.asarray(target[k], dtype),
            velocity=jnp.asarray(velocity[k], dtype),
            mass=jnp.asarray(mass, dtype),
        )
        for k in range(0, frames, window)
    ]
    batched_starts = stack(starts)
    observed = jnp.asarray(target[1 : frames + 1], dtype).reshape(
        windows, window, *target.shape[1:]
    )
    up = (
        int(np.argmax(np.abs(np.asarray(built.params.gravity))))
        if np.any(np.asarray(built.params.gravity))
        else 1
    )
    frame_loss = L.frame_loss_for(loss_name, built.config, built.state.static, up)

    names = [SCENE_KEYS[k] for k in keys]
    params, grow, reallocations = built.params, HEADROOM, 0
    history, grad_norms, evaluations = [], [], 0
    while True:
        neighbors = allocate_windows(sim, params, starts, window * every, grow)
        loss = shooting_loss(sim, frame_loss, batched_starts, neighbors, observed, every)
        try:
            result = fit(
                loss,
                params,
                names,
                max_iterations=max(1, max_iterations - len(history)),
                report=None
                if report is None
                else (lambda i, *rest: report(len(history) + i, *rest)),
                has_aux=True,
            )
        except GradientError as err:
            if err.reason != "overflowed" or reallocations >= 6:
                raise
            # Repair: lists GROWTH× larger, and carry on from the last accepted values.
            history += err.loss_history
            grad_norms += err.grad_norm_history
            evaluations += err.evaluations
            params, grow, reallocations = err.last_accepted, grow * GROWTH, reallocations + 1
            continue
        break
    result.loss_history[:0], result.grad_norm_history[:0] = history, grad_norms
    result.evaluations += evaluations
    _, final = jax.jit(loss)(result.params)
    info = {
        "frames": frames,
        "steps": frames * every,
        "loss": loss_name,
        "window": window,
        "windows": windows,
        "reallocations": reallocations,
        "neighbors_overflowed": bool(jnp.any(overflowed(final))),
    }
    return result, info
