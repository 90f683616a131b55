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
