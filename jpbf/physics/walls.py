"""The domain's walls as boundaries of the density constraint.

Next to a plane wall the SPH sum misses the part of the kernel beyond it: a fluid particle half
a spacing from the wall reads about 20 % under-dense, the unilateral constraint leaves it
alone, and fluid packs onto the wall. Here each wall stands for the rest lattice continued
beyond it (ghost particles of the fluid's mass ρ0/S, never moving), summed in closed form:
a 1D case of the density maps of Koschier & Bender (2017).

For a particle at distance d from a wall, the ghost rows lie at d + (k + ½)·s (s the spacing,
k = 0, 1, …), each a (dim − 1)-dimensional lattice aligned with the particle in the plane, so

    φ(d) = (1/S) Σ_k Σ_q K (h² − |q|² − (d + o_k)²)³₊,    o_k = (k + ½) s,

with S the rest lattice's kernel sum (`LatticeConstants.kernel_sum`) and q the in-plane
lattice points. A lattice particle at any lattice distance from the wall then sums to ρ0
exactly: its fluid neighbours plus ρ0 φ(d) are the full lattice. Where several walls are
within reach (an edge or corner of the box), the regions beyond them overlap; inclusion–
exclusion over the axes keeps each ghost point counted once:

    φ = Σ_{S ⊆ axes, S ≠ ∅} (−1)^{|S|+1} (1/S) Σ_{rows on S} Σ_{q ⊥ S} K (h² − |q|² − Σ z²)³₊.

The density constraint then reads C_i = ρ_i/ρ0 + φ(x_i) − 1, the wall adds ∇φ(x_i) to ∇_i C_i
and λ_i ∇φ(x_i) to Δp_i (it is immovable: no term of its own in the denominator), and the
frame density adds ρ0 φ. The wall is frictionless (no XSPH or vorticity term) and carries no
s_corr. The collision response keeps fluid half a spacing inside the walls, where the first
lattice layer sits: a particle can then never slide between a wall and a static box that
touches it.

`Config.walls = "projection"` restores the old walls: a clip onto the wall planes and no
density term.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math

import jax.numpy as jnp
import numpy as np

from jpbf.physics import kernels

WALL_MODES = ("boundary", "projection")


@dataclasses.dataclass(frozen=True)
class WallTable:
    """The constants of φ for one (dim, spacing, h), computed once (float64).

    Attributes:
      offsets: ghost-row offsets o_k = (k + ½) s beyond a wall, those closer than h, m.
      plane_terms: for each number c of walls met at once (index c − 1), the in-plane
        lattice points of the remaining dim − c axes as (|q|², multiplicity) pairs, m².
      scale: K/S, the poly6 normalisation over the lattice kernel sum, so that
        scale·(h² − r²)³ is a ghost's density as a fraction of ρ0, m⁻⁶.
      h: kernel radius, m.
    """

    offsets: tuple[float, ...]
    plane_terms: tuple[tuple[tuple[float, int], ...], ...]
    scale: float
    h: float


def _plane_lattice(dims: int, spacing: float, h: float) -> tuple[tuple[float, int], ...]:
    """(|q|², count) of the points of a `dims`-dimensional lattice strictly inside radius h."""
    if dims == 0:
        return ((0.0, 1),)
    reach = int(math.ceil(h / spacing))
    counts: dict[int, int] = {}
    for q in itertools.product(range(-reach, reach + 1), repeat=dims):
        n2 = sum(c * c for c in q)
        if n2 * spacing * spacing < h * h:
            counts[n2] = counts.get(n2, 0) + 1
    return tuple((n2 * spacing * spacing, count) for n2, count in sorted(counts.items()))


@functools.lru_cache(maxsize=64)
def wall_table(dim: int, spacing: float, h: float) -> WallTable:
    """The WallTable of a rest lattice of `spacing` with kernel radius `h`."""
    from jpbf.physics.state import lattice_constants

    offsets = []
    k = 0
    while (k + 0.5) * spacing < h:
        offsets.append((k + 0.5) * spacing)
        k += 1
    planes = tuple(_plane_lattice(dim - c, spacing, h) for c in range(1, dim + 1))
    scale = kernels.poly6_constant(dim, h) / lattice_constants(dim, spacing, h).kernel_sum
    return WallTable(tuple(offsets), planes, float(scale), float(h))


def _rows(position, config):
    """The ghost-row distances z [N, dim, R'] along each axis, and dz/dx [N, dim, R'] (+1 for
    the low wall's rows, −1 for the high wall's).

    Where an axis is at least 2h − s wide no particle is in reach of both its walls, so only
    the nearer wall's rows are kept (R' = R); otherwise both walls' (R' = 2R).
    """
    table = wall_table(config.dim, config.spacing, config.kernel_radius)
    offsets = jnp.asarray(table.offsets, position.dtype)
    low = position - jnp.asarray(config.domain_min, position.dtype)
    high = jnp.asarray(config.domain_max, position.dtype) - position
    width = min(hi - lo for lo, hi in zip(config.domain_min, config.domain_max))
    if width >= 2 * config.kernel_radius - config.spacing:
        nearer = jnp.minimum(low, high)
        sign = jnp.where(low <= high, 1.0, -1.0).astype(position.dtype)
        return nearer[..., None] + offsets, jnp.broadcast_to(
            sign[..., None], nearer.shape + offsets.shape
        )
    z = jnp.concatenate([low[..., None] + offsets, high[..., None] + offsets], axis=-1)
    sign = jnp.concatenate([jnp.ones_like(offsets), -jnp.ones_like(offsets)])
    return z, jnp.broadcast_to(sign, z.shape)


def wall_fraction(position, config):
    """φ(x_i) [N] and ∇φ(x_i) [N, dim]: the walls' density as a fraction of ρ0, and its
    gradient (pointing into the walls: moving toward a wall raises the density).

    Each number c of axes met at once (one wall, an edge, a corner) is one broadcast over
    the axis subsets of that size, their ghost rows and the in-plane lattice: u = h² − |q|² −
    Σ z², φ += ±scale Σ u³₊ (inclusion–exclusion: + for odd c), ∂φ/∂z = ∓6 scale z u²₊.
    """
    table = wall_table(config.dim, config.spacing, config.kernel_radius)
    h2 = table.h * table.h
    z, sign = _rows(position, config)  # [N, dim, R]
    n, dim, rows = z.shape
    phi = jnp.zeros((n,), position.dtype)
    grad = jnp.zeros((n, dim), position.dtype)
    for count in range(1, dim + 1):
        subsets = np.asarray(list(itertools.combinations(range(dim), count)))  # [M, count]
        q2 = jnp.asarray([q for q, _ in table.plane_terms[count - 1]], position.dtype)
        weight = (
            (1.0 if count % 2 else -1.0)
            * table.scale
            * jnp.asarray([m for _, m in table.plane_terms[count - 1]], position.dtype)
        )
        # One row per axis of the subset, each along its own array axis: [N, M, R, …, R].
        picked = []
        for c in range(count):
            shape = [n, len(subsets)] + [1] * count
            shape[2 + c] = rows
            picked.append(
                (z[:, subsets[:, c]].reshape(shape), sign[:, subsets[:, c]].reshape(shape))
            )
        z2 = sum(zc * zc for zc, _ in picked)
        u = jnp.maximum(h2 - q2 - z2[..., None], 0.0)  # [N, M, R, …, R, Q]
        reduce = tuple(range(2, 2 + count + 1))
        phi = phi + jnp.sum(weight * u * u * u, axis=(1,) + reduce)
        du = -6.0 * weight * u * u
        for c, (zc, sc) in enumerate(picked):
            grad = grad.at[:, subsets[:, c]].add(jnp.sum(du * (zc * sc)[..., None], axis=reduce))
    return phi, grad


def margin(config) -> float:
    """How far inside the domain's planes the collision response keeps fluid, m: half a
    spacing (the first lattice layer) for boundary walls, 0 for projection walls."""
    return 0.5 * config.spacing if config.walls == "boundary" else 0.0
