"""SPH smoothing kernels of Müller et al. (2003), "Particle-Based Fluid Simulation for
Interactive Applications", as used by Macklin & Müller (2013).

Every kernel is a function of the squared distance `r2` (or the distance) and the kernel
radius `h`, with its normalisation chosen by the spatial dimension so that it integrates to 1
over the disc (2D) or ball (3D) of radius h:

    poly6(r)       = 315/(64 π h⁹) (h² − r²)³        3D
                   =   4/(π h⁸)    (h² − r²)³        2D
    ∇spiky(r)      = −45/(π h⁶)    (h − r)² r̂        3D
                   = −30/(π h⁵)    (h − r)² r̂        2D

Both vanish for r ≥ h. The functions here work on NumPy and JAX arrays alike.
"""

from __future__ import annotations

import math

import jax.numpy as jnp


def poly6_constant(dim: int, h: float) -> float:
    """Normalisation of the poly6 kernel in `dim` dimensions."""
    if dim == 3:
        return 315.0 / (64.0 * math.pi * h**9)
    if dim == 2:
        return 4.0 / (math.pi * h**8)
    raise ValueError(f"dim must be 2 or 3, got {dim}")


def spiky_gradient_constant(dim: int, h: float) -> float:
    """Magnitude prefactor of the spiky kernel's gradient: ∇W = −c (h − r)² r̂."""
    if dim == 3:
        return 45.0 / (math.pi * h**6)
    if dim == 2:
        return 30.0 / (math.pi * h**5)
    raise ValueError(f"dim must be 2 or 3, got {dim}")


def spiky_constant(dim: int, h: float) -> float:
    """Normalisation of the spiky kernel itself, W = c (h − r)³ (used only in tests)."""
    if dim == 3:
        return 15.0 / (math.pi * h**6)
    if dim == 2:
        return 10.0 / (math.pi * h**5)
    raise ValueError(f"dim must be 2 or 3, got {dim}")


def poly6(r2, h: float, dim: int):
    """poly6 kernel value for squared distance `r2`; zero outside the support."""
    d = jnp.maximum(h * h - r2, 0.0)
    return poly6_constant(dim, h) * d * d * d


def spiky(r, h: float, dim: int):
    """Spiky kernel value W(r) = c (h − r)³ (Desbrun & Gascuel 1996)."""
    d = jnp.maximum(h - r, 0.0)
    return spiky_constant(dim, h) * d * d * d


def spiky_gradient_scale(r, h: float, dim: int):
    """Scalar s(r) with ∇W_spiky(x) = s(r) · x, i.e. −c (h − r)² / r.

    Multiplying by the displacement instead of the unit vector avoids a division by r
    where the caller already masks r = 0; `r` must be a safe (non-zero) distance.
    """
    d = jnp.maximum(h - r, 0.0)
    return -spiky_gradient_constant(dim, h) * d * d / r


def safe_distance(r2, tiny):
    """sqrt(r2) whose gradient is finite at r2 = 0 (the double-`where` trick).

    Returns `tiny` where r2 <= tiny², so divisions by the result stay finite.
    """
    positive = r2 > tiny * tiny
    safe_r2 = jnp.where(positive, r2, tiny * tiny)
    return jnp.where(positive, jnp.sqrt(safe_r2), tiny)
