"""Float64 NumPy brute-force versions of the solver's stages (O(N²), no neighbour lists)."""

import math

import numpy as np


def poly6(r2, h, dim):
    c = 315 / (64 * math.pi * h**9) if dim == 3 else 4 / (math.pi * h**8)
    return np.where(r2 < h * h, c * np.clip(h * h - r2, 0, None) ** 3, 0.0)


def spiky_grad(d, h, dim):
    """∇W_spiky(d) for displacement vectors d [..., dim]."""
    c = 45 / (math.pi * h**6) if dim == 3 else 30 / (math.pi * h**5)
    r = np.linalg.norm(d, axis=-1, keepdims=True)
    safe = np.where(r > 0, r, 1.0)
    return np.where((r > 0) & (r < h), -c * (h - r) ** 2 * d / safe, 0.0)


def iteration(x, m, static, h, dim, rho0, eps, k, n, dq, unilateral=True):
    """One Jacobi pass: returns (ρ, λ, Δp)."""
    d = x[:, None, :] - x[None, :, :]
    r2 = np.sum(d * d, -1)
    w = poly6(r2, h, dim)  # includes the self term (r = 0)
    rho = np.sum(m[None, :] * w, axis=1)
    g = spiky_grad(d, h, dim)  # [N, N, dim], g[i, j] = ∇W(x_i − x_j)
    grad_i = np.sum((m / rho0)[None, :, None] * g, axis=1)
    dyn = ~static
    per_j = np.sum(((m / rho0)[None, :, None] * g) ** 2, -1) * dyn[None, :]
    denom = np.sum(grad_i**2, -1) + np.sum(per_j, 1) + eps
    c = rho / rho0 - 1
    if unilateral:
        c = np.maximum(c, 0)
    lam = np.where(dyn, -c / denom, 0.0)
    off = ~np.eye(len(x), dtype=bool)
    s = -k * h * h * (w / poly6((dq * h) ** 2, h, dim)) ** n * off
    coef = (m[None, :] * lam[:, None] + m[:, None] * lam[None, :] + m[None, :] * s) / rho0
    dp = np.sum(coef[..., None] * g, axis=1) * dyn[:, None]
    return rho, lam, dp


def xsph_and_vorticity(x, v, m, static, h, dim, rho0, c_xsph, eps_vort, dt):
    """Velocity after XSPH and vorticity confinement (both from the same v), both summed over
    fluid neighbours only (static ones are frictionless walls)."""
    d = x[:, None, :] - x[None, :, :]
    r2 = np.sum(d * d, -1)
    off = ~np.eye(len(x), dtype=bool)
    w = poly6(r2, h, dim) * off
    g = spiky_grad(d, h, dim)
    dyn = ~static
    vol = (m / rho0 * dyn)[None, :]
    vij = v[None, :, :] - v[:, None, :]  # v_j − v_i
    xsph = c_xsph * np.sum((vol * w)[..., None] * vij, axis=1)
    if dim == 3:
        omega = np.sum(vol[..., None] * np.cross(g, vij), axis=1)
        norm = np.linalg.norm(omega, axis=1)
    else:
        omega = np.sum(vol * (g[..., 0] * vij[..., 1] - g[..., 1] * vij[..., 0]), axis=1)
        norm = np.abs(omega)
    eta = np.sum((vol * (norm[None, :] - norm[:, None]))[..., None] * g, axis=1)
    normal = eta / np.maximum(np.linalg.norm(eta, axis=1, keepdims=True), 1e-12)
    if dim == 3:
        force = eps_vort * np.cross(normal, omega)
    else:
        force = eps_vort * np.stack([normal[:, 1] * omega, -normal[:, 0] * omega], 1)
    return (v + xsph + dt * force) * dyn[:, None]


def wall_ghost_fraction(x, lo, hi, spacing, h, dim):
    """The walls' density over ρ0 at points x [M, dim] by brute force: the poly6 sum over
    explicit ghost points, over the rest lattice's kernel sum. Along each axis a point's
    lattice is its own coordinate plus whole spacings inside the box, continued beyond each wall
    at (k + ½) spacings from it; the ghosts are the product points with a coordinate beyond a
    wall. For points on the seeding lattice this is the lattice continued beyond the walls; off
    the lattice it matches `walls.wall_fraction` where one wall is within reach."""
    reach = int(np.ceil(h / spacing)) + 1
    n = np.arange(-reach, reach + 1)
    offsets = (np.arange(reach) + 0.5) * spacing
    lattice = np.stack(np.meshgrid(*[n * spacing] * dim, indexing="ij"), -1).reshape(-1, dim)
    kernel_sum = np.sum(poly6(np.sum(lattice**2, -1), h, dim))
    out = np.zeros(len(x))
    for i, p in enumerate(x):
        axes, outside = [], []
        for a in range(dim):
            inside = p[a] + n * spacing
            inside = inside[(inside > lo[a]) & (inside < hi[a])]
            beyond = np.concatenate([lo[a] - offsets, hi[a] + offsets])
            axes.append(np.concatenate([inside, beyond]))
            outside.append(
                np.concatenate([np.zeros(len(inside), bool), np.ones(len(beyond), bool)])
            )
        points = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dim)
        ghost = np.stack(np.meshgrid(*outside, indexing="ij"), -1).reshape(-1, dim).any(-1)
        out[i] = np.sum(poly6(np.sum((points[ghost] - p) ** 2, -1), h, dim)) / kernel_sum
    return out
