"""Differentiable losses comparing simulated particles with observations.

Real observations do not track particles, so besides the particle-position loss (synthetic
data, correspondence known) there are correspondence-free ones, each a smooth function of the
positions:

* `occupancy_loss` – fluid mass splatted onto a regular grid with a Gaussian kernel,
  compared cell by cell (what a volumetric or depth scan sees);
* `height_field_loss` – the free-surface height over columns of the floor, taken as a
  soft maximum of the particles' heights in each column;
* `surge_front_loss` – the dam-break surge front, a soft maximum of the particles' x.

Smoothness: the splat and soft maxima are smooth in the positions; the rollout itself is not
everywhere (box projection, the unilateral clamp), so a loss is smooth only where no particle
crosses a wall or a clamp under a small parameter change.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp


def _fluid_weights(static, dtype):
    return jnp.asarray(jnp.logical_not(static), dtype)


def position_loss(position, target, static):
    """Mean squared distance between corresponding fluid particles, m²."""
    w = _fluid_weights(static, position.dtype)
    return jnp.sum(w * jnp.sum((position - target) ** 2, axis=1)) / jnp.maximum(jnp.sum(w), 1.0)


def occupancy_grid(position, static, lo, hi, cells, width):
    """Fluid occupancy on a grid of `cells` per axis over [lo, hi]: each particle spreads a
    normalised Gaussian of standard deviation `width` (m) over the cell centres."""
    dim = position.shape[1]
    w = _fluid_weights(static, position.dtype)
    axes = [lo[d] + (hi[d] - lo[d]) * (jnp.arange(cells[d]) + 0.5) / cells[d] for d in range(dim)]
    # Separable: one [N, cells_d] factor per axis, combined by an einsum.
    factors = [
        jnp.exp(-0.5 * ((position[:, d : d + 1] - axes[d][None, :]) / width) ** 2)
        for d in range(dim)
    ]
    factors = [f / jnp.maximum(jnp.sum(f, axis=1, keepdims=True), 1e-30) for f in factors]
    letters = "abc"[:dim]
    spec = ",".join(f"n{c}" for c in letters) + ",n->" + letters
    return jnp.einsum(spec, *factors, w)


def occupancy_loss(position, target_position, static, lo, hi, cells, width):
    """Mean squared difference of the two occupancy grids, normalised by the target's mean
    square (dimensionless; 0 when identical)."""
    a = occupancy_grid(position, static, lo, hi, cells, width)
    b = occupancy_grid(target_position, static, lo, hi, cells, width)
    return jnp.mean((a - b) ** 2) / jnp.maximum(jnp.mean(b**2), 1e-30)


def height_field(position, static, lo, hi, columns, width, up: int = 1, sharpness: float = 200.0):
    """Free-surface height per column (columns over the axes other than `up`), m.

    A particle belongs to a column with the compact weight (1 − d²/width²)³ of its horizontal
    distance d to the column's centre (zero beyond `width`, so no particle of a far column
    leaks in); the height is the weighted soft maximum (1/s) log(Σ m e^{s y} / Σ m) with
    sharpness s in 1/m. A column with no particle reads 0.
    """
    dim = position.shape[1]
    horizontal = [d for d in range(dim) if d != up]
    w = _fluid_weights(static, position.dtype)
    grids = [
        lo[d] + (hi[d] - lo[d]) * (jnp.arange(columns[k]) + 0.5) / columns[k]
        for k, d in enumerate(horizontal)
    ]
    mesh = jnp.stack(jnp.meshgrid(*grids, indexing="ij"), -1).reshape(-1, len(horizontal))
    d2 = sum((position[None, :, d] - mesh[:, k : k + 1]) ** 2 for k, d in enumerate(horizontal))
    member = jnp.maximum(1.0 - d2 / width**2, 0.0) ** 3 * w[None, :]
    total = jnp.sum(member, axis=1)
    occupied = total > 0
    height = position[None, :, up]
    top = jnp.max(jnp.where(member > 0, height, -jnp.inf), axis=1, keepdims=True)
    top = jax.lax.stop_gradient(jnp.where(occupied[:, None], top, 0.0))  # for stability only
    # Non-members are excluded before the exponential (e^{s(y − top)} may overflow there).
    exponent = jnp.where(member > 0, sharpness * (height - top), -jnp.inf)
    ratio = jnp.sum(member * jnp.exp(exponent), axis=1) / jnp.where(occupied, total, 1.0)
    soft = top[:, 0] + jnp.log(jnp.where(occupied, ratio, 1.0)) / sharpness
    return jnp.where(occupied, soft, 0.0)


def height_field_loss(position, target_position, static, lo, hi, columns, width, up: int = 1):
    """Mean squared difference of the free-surface heights over the columns, m²."""
    a = height_field(position, static, lo, hi, columns, width, up)
    b = height_field(target_position, static, lo, hi, columns, width, up)
    return jnp.mean((a - b) ** 2)


def surge_front(position, static, axis: int = 0, sharpness: float = 200.0):
    """Soft maximum of the fluid particles' coordinate along `axis` (the surge front), m."""
    w = _fluid_weights(static, position.dtype)
    return (
        logsumexp(sharpness * position[:, axis], b=w) / sharpness
        - jnp.log(jnp.maximum(jnp.sum(w), 1.0)) / sharpness
    )


def surge_front_loss(position, target_position, static, axis: int = 0):
    """Squared difference of the two surge fronts, m²."""
    return (surge_front(position, static, axis) - surge_front(target_position, static, axis)) ** 2
