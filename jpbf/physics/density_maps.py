"""Density maps: a body's rest lattice over the kernel, stored as the distance of the plane
that would count as much (built once per mesh body, NumPy/SciPy, float64).

One tangent plane per body counts a face exactly, but at a concave edge or corner of one
body it misses the second and third walls (a fluid particle there reads 16–30 % under-dense)
and at a convex edge it counts lattice the body does not hold. The map integrates the body
itself: for each node x of the body's grid,

    φ(x) = φ_plane(D(x)) · I_B(x) / I_H(D(x)),

with I_B(x) = ∫_B W(x − y) dy the kernel's share inside the body (a smoothed occupancy of
D < 0 on a grid of a quarter spacing, convolved with poly6 by FFT), and I_H(d) the same
integral over the half-space beyond a plane at distance d (the same discrete kernel's
marginal, so the two share their discretisation). On a face, and on a surface curved
gently within h, the ratio is 1 and φ is the plane's lattice sum (`bodies.planar_fraction`);
at an edge or corner the ratio carries the body's true shape (the volume maps of Bender et
al. 2019, normalised by the plane so that a face stays exact on the lattice).

The map stores δ(x) = φ_plane⁻¹(φ(x)): the distance of the plane whose lattice sum is φ,
equal to D on faces (so trilinear interpolation is as exact there as the distance field's),
D inside the body, and max(D, h − s/2) where nothing is in reach. The step reads δ and ∇δ
like a box's density plane (`bodies.plane_roles`).
"""

from __future__ import annotations

import numpy as np

# Part of every cached map's key: raise it when the map changes.
MAP_VERSION = 1

# The occupancy grid's node spacing, in particle spacings: the integrals' error falls as its
# square.
FINE = 0.25


def _linear_upsample(values: np.ndarray, k: int) -> np.ndarray:
    """Values at every node of a grid k times finer (nodes kept), multilinear."""
    out = values
    for axis in range(values.ndim):
        n = out.shape[axis]
        u = np.arange((n - 1) * k + 1) / k
        base = np.minimum(np.floor(u).astype(int), n - 2)
        frac = (u - base).reshape([-1 if a == axis else 1 for a in range(values.ndim)])
        lo = np.take(out, base, axis=axis)
        hi = np.take(out, base + 1, axis=axis)
        out = lo + frac * (hi - lo)
    return out


def _kernel(dim: int, h: float, cell: float) -> np.ndarray:
    """poly6 on a grid of node spacing `cell` about its centre, summing to 1."""
    reach = int(np.floor(h / cell))
    axis = np.arange(-reach, reach + 1) * cell
    r2 = sum(np.meshgrid(*([axis * axis] * dim), indexing="ij"))
    w = np.maximum(h * h - r2, 0.0) ** 3
    return w / np.sum(w)


def _occupancy(d, cell):
    """A smoothed inside indicator of D < 0, one fine cell wide (area-exact for a plane)."""
    return np.clip(0.5 - d / cell, 0.0, 1.0)


def density_distance(distance: np.ndarray, cell: float, dim: int, spacing: float, h: float):
    """δ [*shape] at the nodes of a grid (node spacing `cell`) on which the body's distance
    D [*shape] was sampled (module docstring). The grid must reach h beyond the body's
    surface wherever fluid can be."""
    from scipy import signal

    from jpbf.physics import bodies

    refine = max(1, round(cell / (FINE * spacing)))
    fine_cell = cell / refine
    fine = _linear_upsample(np.asarray(distance, np.float64), refine)
    kernel = _kernel(dim, h, fine_cell)
    share = signal.fftconvolve(_occupancy(fine, fine_cell), kernel, mode="same")
    share = share[tuple(slice(None, None, refine) for _ in range(dim))]

    # I_H(d): the kernel's marginal along one axis against a half-space's occupancy.
    marginal = np.sum(kernel, axis=tuple(range(1, dim)))
    z = (np.arange(marginal.size) - marginal.size // 2) * fine_cell
    d = np.maximum(np.asarray(distance, np.float64), 0.0)
    half_space = np.zeros_like(d)
    for weight, offset in zip(marginal, z):
        half_space += weight * _occupancy(d[...] - offset, fine_cell)

    table_d, table_phi = bodies._planar_table(dim, spacing, h)
    plane_phi = np.interp(d, table_d, table_phi, right=0.0)
    reached = half_space > 1e-9
    ratio = np.where(reached, share / np.where(reached, half_space, 1.0), 0.0)
    phi = plane_phi * ratio
    far = float(table_d[-1])
    # φ is decreasing in d along the table: invert it (0 at or above the top).
    delta = np.interp(phi, table_phi[::-1], table_d[::-1], left=far, right=0.0)
    delta = np.where(phi <= 0.0, np.maximum(distance, far), delta)
    return np.where(distance < 0.0, distance, delta)
