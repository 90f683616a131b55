"""Losses comparing simulated particles with a target run's, frame by frame.

The particle-position loss needs the correspondence a synthetic target has; the others
compare what an observation records, through the observation operators of
`jpbf.inverse.observe` (one family: the same front, height and occupancy that `jpbf observe`
writes and `jpbf fit` reads), applied to both runs' positions:

* "occupancy": the fraction of each pixel (the kernel radius wide, over the domain) covered
  by fluid, compared pixel by pixel relative to the target's mean square;
* "height": the fluid's depth over columns the kernel radius apart, along gravity's axis;
* "front": the surge front along x.

Smoothness: the operators are continuous in the positions, the front smooth, height and
occupancy piecewise linear (the overlaps of the particles' cells with columns and pixels);
the rollout itself is not smooth everywhere (box projection, the unilateral clamp), so a loss
is smooth only where no particle crosses a wall, a clamp or a pixel's edge under a small
parameter change.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

LOSSES = ("positions", "occupancy", "height", "front")


def _fluid_weights(static, dtype):
    return jnp.asarray(jnp.logical_not(static), dtype)


def position_loss(position, target, static):
    """Mean squared distance between corresponding fluid particles, m²."""
    w = _fluid_weights(static, position.dtype)
    return jnp.sum(w * jnp.sum((position - target) ** 2, axis=1)) / jnp.maximum(jnp.sum(w), 1.0)


def observation_loss(operator, position, target, static, relative: bool = False):
    """Mean squared difference of one observation operator (`observe.Operator`) on the two
    runs' fluid, in its units squared; `relative`: over the target's mean square."""
    fluid = jnp.logical_not(static)
    a, b = operator(position, fluid), operator(target, fluid)
    error = jnp.mean((a - b) ** 2)
    return error / jnp.maximum(jnp.mean(b**2), 1e-30) if relative else error


def operator_for(name: str, config, up: int = 1):
    """The observation operator a loss `name` compares, over the domain of `config`."""
    from jpbf.inverse import observe

    lo, hi = np.asarray(config.domain_min, float), np.asarray(config.domain_max, float)
    return observe.Operator.over(name, lo, hi, config.spacing, config.kernel_radius, up)


def frame_loss_for(name: str, config, static, up: int = 1):
    """loss(x, target) of one frame for a loss `name` (`LOSSES`), dimensionless: positions,
    height and front over h², occupancy relative to the target's."""
    h = config.kernel_radius
    if name == "positions":
        return lambda x, y: position_loss(x, y, static) / h**2
    operator = operator_for(name, config, up)
    if name == "occupancy":
        return lambda x, y: observation_loss(operator, x, y, static, relative=True)
    return lambda x, y: observation_loss(operator, x, y, static) / h**2
