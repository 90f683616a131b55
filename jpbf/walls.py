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

from jpbf import kernels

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
    from jpbf.state import lattice_constants

    offsets = []
    k = 0
    while (k + 0.5) * spacing < h:
        offsets.append((k + 0.5) * spacing)
        k += 1
    planes = tuple(_plane_lattice(dim - c, spacing, h) for c in range(1, dim + 1))
    scale = kernels.poly6_constant(dim, h) / lattice_constants(dim, spacing, h).kernel_sum
    return WallTable(tuple(offsets), planes, float(scale), float(h))


def _rows(position, config):
    """Per axis, the ghost-row distances z [N, 2R] beyond the low and the high wall; and
    dz/dx [2R] (+1 for the low wall's rows, −1 for the high wall's)."""
    table = wall_table(config.dim, config.spacing, config.kernel_radius)
    offsets = jnp.asarray(table.offsets, position.dtype)
    sign = jnp.concatenate([jnp.ones_like(offsets), -jnp.ones_like(offsets)])
    rows = []
    for a in range(config.dim):
        low = position[:, a] - config.domain_min[a]
        high = config.domain_max[a] - position[:, a]
        z = jnp.concatenate([low[:, None] + offsets, high[:, None] + offsets], axis=1)
        rows.append(z)
    return rows, sign


def wall_fraction(position, config):
    """φ(x_i) [N] and ∇φ(x_i) [N, dim]: the walls' density as a fraction of ρ0, and its
    gradient (pointing into the walls: moving toward a wall raises the density)."""
    table = wall_table(config.dim, config.spacing, config.kernel_radius)
    dtype = position.dtype
    h2 = table.h * table.h
    rows, sign = _rows(position, config)
    n = position.shape[0]
    phi = jnp.zeros((n,), dtype)
    grad = [jnp.zeros((n,), dtype) for _ in range(config.dim)]
    for count in range(1, config.dim + 1):
        weight = (1.0 if count % 2 else -1.0) * table.scale
        for axes in itertools.combinations(range(config.dim), count):
            # Broadcast each axis's rows along its own dimension: z2 [N, 2R, 2R, …].
            shaped = []
            for position_in_subset, a in enumerate(axes):
                shape = [n] + [1] * count
                shape[1 + position_in_subset] = -1
                shaped.append(rows[a].reshape(shape))
            z2 = sum(z * z for z in shaped)
            for q2, multiplicity in table.plane_terms[count - 1]:
                u = jnp.maximum(h2 - q2 - z2, 0.0)
                reduce_axes = tuple(range(1, count + 1))
                phi = phi + (weight * multiplicity) * jnp.sum(u * u * u, axis=reduce_axes)
                # d/dz of u³ is −6 z u²; dz/dx is ±1 (low/high wall).
                du = (-6.0 * weight * multiplicity) * u * u
                for position_in_subset, a in enumerate(axes):
                    s_shape = [1] * (count + 1)
                    s_shape[1 + position_in_subset] = -1
                    dz = shaped[position_in_subset] * sign.astype(dtype).reshape(s_shape)
                    grad[a] = grad[a] + jnp.sum(du * dz, axis=reduce_axes)
    return phi, jnp.stack(grad, axis=1)



def margin(config) -> float:
    """How far inside the domain's planes the collision response keeps fluid, m: half a
    spacing (the first lattice layer) for boundary walls, 0 for projection walls."""
    return 0.5 * config.spacing if config.walls == "boundary" else 0.0
