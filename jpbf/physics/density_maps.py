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
MAP_VERSION = 2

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


def _counted_elsewhere(shape, origin, cell, domain, boxes) -> np.ndarray:
    """[*shape] what a body leaves to other boundaries, on a grid of node spacing `cell`
    from `origin`: the region outside the domain (its walls count the lattice beyond them)
    and inside the given boxes (each counts its own cells), smoothed one cell wide as
    `_occupancy` is. Separable per axis, so no coordinate array of the grid is formed."""
    dim = len(shape)
    axes = [origin[d] + cell * np.arange(shape[d]) for d in range(dim)]

    def inside(lo, hi):
        out = np.ones(shape)
        for d in range(dim):
            w = np.clip(0.5 + (axes[d] - lo[d]) / cell, 0, 1)
            w = w * np.clip(0.5 + (hi[d] - axes[d]) / cell, 0, 1)
            out = out * w.reshape([-1 if a == d else 1 for a in range(dim)])
        return out

    kept = inside(*domain) if domain is not None else np.ones(shape)
    for lo, hi in boxes:
        kept = kept * (1.0 - inside(lo, hi))
    return 1.0 - kept


def density_distance(
    distance: np.ndarray,
    cell: float,
    dim: int,
    spacing: float,
    h: float,
    origin=None,
    domain=None,
    boxes=(),
):
    """δ [*shape] at the nodes of a grid (node spacing `cell`, first node at `origin`) on
    which the body's distance D [*shape] was sampled (module docstring). The grid must reach
    h beyond the body's surface wherever fluid can be.

    A body that does not move may leave part of itself to other boundaries: `domain`, the
    (lo, hi) corners of walls that count the lattice beyond them, and `boxes`, static boxes
    that count their own cells. The body's share of the common part E is taken off its own
    at the body's ratio: φ = c(D) (I_B − I_{B∩E}), with c(d) = φ_plane(d)/I_H(d) the plane's
    lattice sum over its integral. Exact where the two surfaces coincide (a container's floor
    on the domain's floor counts nothing); where they meet square (its wall standing on the
    floor) the common part lies further off than D and c(D) takes too much of it: the corner
    reads 1.8 % under ρ0 (`tests/test_bodies.py`), where the whole body's map read 3 % over;
    so a container standing on the floor, or a mesh beside a box, counts their common
    lattice once."""
    from scipy import signal

    from jpbf.physics import bodies

    refine = max(1, round(cell / (FINE * spacing)))
    fine_cell = cell / refine
    fine = _linear_upsample(np.asarray(distance, np.float64), refine)
    kernel = _kernel(dim, h, fine_cell)
    occupancy = _occupancy(fine, fine_cell)
    if domain is not None or boxes:
        # Less the common part: the smoothed indicators' minimum, area-exact where the two
        # surfaces coincide.
        elsewhere = _counted_elsewhere(fine.shape, origin, fine_cell, domain, boxes)
        occupancy = occupancy - np.minimum(occupancy, elsewhere)
    share = signal.fftconvolve(occupancy, kernel, mode="same")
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
    phi = np.maximum(plane_phi * ratio, 0.0)
    far = float(table_d[-1])
    # φ is decreasing in d along the table: invert it (0 at or above the top).
    delta = np.interp(phi, table_phi[::-1], table_d[::-1], left=far, right=0.0)
    delta = np.where(phi <= 0.0, np.maximum(distance, far), delta)
    return np.where(distance < 0.0, distance, delta)
