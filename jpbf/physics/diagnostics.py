"""Per-frame checks of what a run is doing to the fluid, beyond the density error.

The density error sums masses with the kernel, so it shares every blind spot of that sum.
The checks here count particles instead, and look where the sum cannot:

* `number_density`: over bulk fluid (not at a free surface), the mean kernel-weighted number
  of particles around each, over the rest lattice's, with the walls' ghost lattice counted
  (`walls.wall_fraction`, whichever wall mode runs): 1 at rest, above 1 where fluid compacts
  (for example packs onto a wall), below where it inflates. Masses play no part.
* `expansion_mean`: the mean over bulk fluid of max(1 − ρ/ρ0, 0): what the compression figure
  leaves out.
* `leaks` (on the host, `LeakMap`): fluid particles inside a static region, or in a pocket of
  the domain that static particles seal off from where the fluid started (behind a floor).

A particle is at a free surface where its neighbourhood is one-sided: the kernel-weighted mean
offset of its neighbours (walls' ghosts included) exceeds `SURFACE_OFFSET` h. Inside a rest
lattice, next to a wall or a static box included, that offset is 0; a flat free surface
gives about 0.3 h. Bulk fluid is fluid with no surface particle within h.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jpbf.physics import bodies, solver, walls
from jpbf.physics import neighbors as nbr
from jpbf.physics.state import Config, lattice_points

# A neighbourhood offset above this fraction of h marks a free-surface particle.
SURFACE_OFFSET = 0.1
# A run is flagged where the bulk number density leaves 1 by more than this...
NUMBER_DENSITY_TOLERANCE = 0.05
# ...or the bulk fluid's mean expansion exceeds this.
EXPANSION_TOLERANCE = 0.03


class FrameChecks(NamedTuple):
    """Scalars of one frame (all over fluid particles)."""

    density_error_mean: jnp.ndarray  # mean of max(ρ/ρ0 − 1, 0)
    density_error_max: jnp.ndarray
    expansion_mean: jnp.ndarray  # over bulk fluid, of max(1 − ρ/ρ0, 0)
    number_density: jnp.ndarray  # over bulk fluid, kernel number density over the lattice's
    bulk_fraction: jnp.ndarray  # of fluid particles not at a free surface


@functools.lru_cache(maxsize=64)
def _moment_scale(dim: int, spacing: float, h: float) -> float:
    """h Σ (h² − r²)² over the rest lattice (self included): normalises the offset."""
    u = np.clip(h * h - np.sum(lattice_points(dim, spacing, h) ** 2, axis=1), 0, None)
    return float(h * np.sum(u * u))


def frame_checks(
    position, idx, rho, dynamic, rest_density, config: Config, wall=None
) -> FrameChecks:
    """The checks of one frame from its positions [N, dim], neighbour indices [N, K] and SPH
    density [N] (walls included); `wall` is `walls.wall_fraction(position, config)` where the
    caller has it already."""
    h = config.kernel_radius
    n = position.shape[0]
    valid = idx < n
    j = jnp.minimum(idx, n - 1)
    # Offsets x_j − x_i as one [N, K] array per axis (gathering columns, not [N, K, dim] rows).
    offset = [position[:, d][j] - position[:, d : d + 1] for d in range(config.dim)]
    r2 = sum(o * o for o in offset)
    u = jnp.where(valid, jnp.maximum(h * h - r2, 0.0), 0.0)
    u2 = u * u
    table = walls.wall_table(config.dim, config.spacing, h)
    phi, grad_phi = walls.wall_fraction(position, config) if wall is None else wall
    # Number density: Σ_j W_ij / S (self included) plus the ghosts' φ.
    number = table.scale * (h**6 + jnp.sum(u2 * u, axis=1)) + phi
    # Mean neighbour offset with weight (h² − r²)²; the ghosts' part is ∇φ / (6 scale).
    moment = [
        jnp.sum(o * u2, axis=1) + grad_phi[:, d] / (6.0 * table.scale) for d, o in enumerate(offset)
    ]
    moment = jnp.sqrt(sum(m * m for m in moment)) / _moment_scale(config.dim, config.spacing, h)
    # Bulk: neither the particle nor any neighbour at a free surface (splashes and thin
    # sheets, under-dense by nature, are left out; a body of fluid that inflates is not).
    # Only fluid has a free surface: a thin static wall's one-sided neighbourhood is no surface.
    surface = dynamic & (moment >= SURFACE_OFFSET)
    near_surface = jnp.any(valid & surface[j], axis=1)
    bulk = dynamic & ~surface & ~near_surface
    return checks_of(rho, number, bulk, dynamic, rest_density)


def checks_of(rho, number, bulk, dynamic, rest_density) -> FrameChecks:
    """The frame's scalars from per-particle density ρ (walls included), kernel number
    density and bulk flags [N]."""
    count = jnp.maximum(jnp.sum(dynamic), 1)
    # No bulk fluid (a thin film, spray): the bulk figures are NaN, not 0.
    bulk_count = jnp.sum(bulk)
    nothing = jnp.where(bulk_count > 0, 0.0, jnp.nan)
    bulk_count = jnp.maximum(bulk_count, 1)
    compression_mean, compression_max = solver.density_error(rho, rest_density, dynamic)
    expansion = jnp.where(bulk, jnp.maximum(1.0 - rho / rest_density, 0.0), 0.0)
    return FrameChecks(
        density_error_mean=compression_mean,
        density_error_max=compression_max,
        expansion_mean=jnp.sum(expansion) / bulk_count + nothing,
        number_density=jnp.sum(jnp.where(bulk, number, 0.0)) / bulk_count + nothing,
        bulk_fraction=jnp.sum(bulk) / count,
    )


def native_frame(position, idx, mass, dynamic, rest_density, config: Config, planes=None):
    """The frame density [N] (walls included) and `FrameChecks` in one compiled pass over
    the pairs (`jpbf.native.frame`): what `solver.frame_density` and `frame_checks` compute,
    without their dense per-particle wall broadcasts. A diagnostic: no derivatives flow.
    `planes`: the bodies' `bodies.Planes` at the positions (`bodies.frame_planes`), whose
    density planes the pass counts as `bodies.boundary_terms` does, or None.
    `idx` None: the pass finds the neighbours itself (`jpbf.native.frame_search`), on the
    native search's grid and in its order, so the sums are those on the native search's
    lists to the bit, with no list to write and none to overflow."""
    from jpbf import native

    h = config.kernel_radius
    table = walls.wall_table(config.dim, config.spacing, h)
    position = jax.lax.stop_gradient(position)
    mass = jax.lax.stop_gradient(mass)
    common = dict(
        h=h,
        lo=config.domain_min,
        hi=config.domain_max,
        walls=dict(margin=0.0, scale=table.scale, offsets=table.offsets, planes=table.plane_terms),
        moment_scale=_moment_scale(config.dim, config.spacing, h),
        surface_offset=SURFACE_OFFSET,
    )
    flags = dynamic.astype(jnp.int8)
    if planes is not None:
        common["plane_roles"] = bodies.plane_roles(config)
        planes = jax.lax.stop_gradient(planes.packed())
    if idx is None:
        counts, size = nbr.native_cell_grid(config)
        sums = native.frame_search(
            position,
            mass,
            flags,
            planes,
            **common,
            cell_lo=config.domain_min,
            cell_size=size,
            counts=counts,
            h2=h**2,
        )
    else:
        sums = native.frame(position, idx, mass, flags, planes, **common)
    rho, phi, number, bulk = sums
    rho = rho + rest_density * phi
    return rho, checks_of(rho, number, bulk.astype(bool), dynamic, rest_density)


@dataclasses.dataclass(frozen=True)
class LeakMap:
    """Cells of one spacing over the domain: those holding a static particle, and those that
    the initial fluid can reach through cells free of static particles (face to face).

    Built from the particles that stay static and in place for the whole run and counted over
    those that are fluid for the whole run: a group that an event unlocks, disables or
    enables, or that a motion moves, is in neither (its static cells change, by design).
    """

    origin: np.ndarray
    spacing: float
    shape: tuple
    static_cell: np.ndarray  # bool [shape]
    enclosed: np.ndarray  # bool [shape], static cells whose face neighbours are all static
    reachable: np.ndarray  # bool [shape]
    fluid: np.ndarray  # bool [N], the particles counted

    @classmethod
    def build(cls, position, static, config: Config, changing=None) -> "LeakMap":
        """From the initial positions and static flags; `changing` [N] marks particles whose
        flags events change (left out of map and count)."""
        from scipy import ndimage

        position, static = np.asarray(position, float), np.asarray(static, bool)
        steady = np.ones(len(static), bool) if changing is None else ~np.asarray(changing, bool)
        walls, fluid = static & steady, ~static & steady
        origin = np.asarray(config.domain_min, float)
        extent = np.asarray(config.domain_max, float) - origin
        shape = tuple(int(c) for c in np.maximum(np.ceil(extent / config.spacing - 1e-9), 1))
        static_cell = np.zeros(shape, bool)
        static_cell[_cells(position[walls], origin, config.spacing, shape)] = True
        labels, _ = ndimage.label(~static_cell)
        start = np.unique(labels[_cells(position[~static], origin, config.spacing, shape)])
        reachable = np.isin(labels, start[start > 0])
        # Beyond the domain counts as static: a floor on the domain's floor encloses its cells.
        enclosed = ndimage.binary_erosion(static_cell, border_value=1)
        return cls(origin, float(config.spacing), shape, static_cell, enclosed, reachable, fluid)

    def count(self, position) -> int:
        """Fluid particles inside a static region (a static cell whose face neighbours are all
        static or outside the domain) or in a cell the initial fluid could not reach."""
        if not self._any_leaky:  # a scene without such cells (no static particles): none
            return 0
        position = np.asarray(position, float)[self.fluid]
        cells = _cells(position, self.origin, self.spacing, self.shape)
        return int(np.count_nonzero(self._leaky[np.ravel_multi_index(cells, self.shape)]))

    @functools.cached_property
    def _leaky(self) -> np.ndarray:
        """[cells] bool, flat: the cells that `count` counts a fluid particle in."""
        sealed = ~self.static_cell & ~self.reachable
        return (self.enclosed | sealed).ravel()

    @functools.cached_property
    def _any_leaky(self) -> bool:
        return bool(self._leaky.any())


def changing_groups(groups: dict, data: dict, n: int) -> np.ndarray:
    """[n] bool: the particles of every group that a scene's `[[events]]` or `[[motion]]`
    name (their static cells change during the run: `LeakMap` leaves them out)."""
    changing = np.zeros(n, bool)
    for entry in (data.get("events") or []) + (data.get("motion") or []):
        if entry["group"] in groups:  # an implicit body moving has no particles here
            changing |= np.asarray(groups[entry["group"]])
    return changing


def _cells(position, origin, spacing, shape):
    index = np.floor((position - origin) / spacing).astype(np.intp)
    np.clip(index, 0, np.asarray(shape) - 1, out=index)
    return tuple(index.T)


def warnings(series: dict) -> list[str]:
    """One line for each check that is off, from per-frame series (arrays over frames).

    Leaks count in any frame. Compaction and expansion count in the last frame: a flowing
    unilateral fluid opens under-dense regions where it is stretched (5–7 % in the built-in
    dam breaks at impact) and closes them again; a run that ends compacted or inflated is off.
    """
    lines = []
    leaks = np.asarray(series.get("leaks", []))
    if leaks.size and leaks.max() > 0:
        first = int(np.argmax(leaks > 0))
        lines.append(
            f"fluid leaked into static regions or behind a floor: {int(leaks.max())} "
            f"particles (first in frame {first}); try solver.substeps or thicker walls"
        )
    number = np.asarray(series.get("number_density", []), float)
    expansion = np.asarray(series.get("expansion_mean", []), float)
    last_number = number[-1] if number.size and np.isfinite(number[-1]) else 1.0
    last_expansion = expansion[-1] if expansion.size and np.isfinite(expansion[-1]) else 0.0
    if last_number > 1.0 + NUMBER_DENSITY_TOLERANCE:
        lines.append(
            f"the fluid ends compacted: bulk number density {last_number:.3f} × the rest "
            f"lattice's (tolerance {NUMBER_DENSITY_TOLERANCE:.0%}); more iterations or a "
            "smaller dt hold it closer"
        )
    elif last_number < 1.0 - NUMBER_DENSITY_TOLERANCE or last_expansion > EXPANSION_TOLERANCE:
        lowest = 1.0 - NUMBER_DENSITY_TOLERANCE
        lines.append(
            f"the bulk fluid ends under-dense: number density {last_number:.3f} × the rest "
            f"lattice's (off below {lowest:.2f}), mean expansion {last_expansion:.2%} (off "
            f"above {EXPANSION_TOLERANCE:.0%}); the unilateral constraint leaves stretched "
            'fluid under-dense, solver.constraint = "bilateral" holds it at ρ0 (at more '
            "compression)"
        )
    return lines
