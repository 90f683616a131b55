"""Neighbour search over jax-md cell lists (Dense format), with overflow made visible.

jax-md's lists have static capacities: `allocate` runs on the host and fixes them, `update`
runs inside jit/scan/grad/vmap. Overflow never raises there: it sets a sticky error flag, and
a truncated list silently loses neighbours. `overflowed` reads that flag; the rollout checks it
after each chunk and re-allocates (see `rollout`).

Padded slots hold the index N. Every consumer must mask `idx < N` (JAX clamps the
out-of-range gather to N − 1, which would make the last particle its own neighbour).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from jpbf.state import Config


def _jax_md():
    # jax-md pulls in flax, optax and more (seconds of import): only where a simulation starts.
    from jax_md import partition, space

    return partition, space


@dataclasses.dataclass(frozen=True)
class NeighborSearch:
    """Builds and updates neighbour lists for one domain and kernel radius.

    Coordinates are shifted to start at the domain's minimum corner: jax-md's cell grid
    wraps with the box period even in free space, so it must see coordinates in [0, L).
    The grid box gets one kernel radius of margin over the domain.
    """

    config: Config

    @property
    def _grid_origin(self):
        return jnp.asarray(self.config.domain_min, dtype=self.config.jnp_dtype)

    def _neighbor_fn(self, capacity_multiplier: float):
        partition, space = _jax_md()
        cfg = self.config
        extent = np.asarray(cfg.domain_max) - np.asarray(cfg.domain_min)
        box = jnp.asarray(extent + cfg.kernel_radius, dtype=cfg.jnp_dtype)
        displacement, _ = space.free()
        return partition.neighbor_list(
            displacement,
            box,
            r_cutoff=cfg.kernel_radius,
            dr_threshold=0.0,
            capacity_multiplier=capacity_multiplier,
            format=partition.Dense,
        )

    def allocate(self, position, capacity: int | None = None, cell_capacity: int | None = None):
        """Host-side allocation (not jittable).

        Capacities are measured on `position` times the configured slack, unless given: a
        resumed run passes the capacities it had, so that it repeats the same arithmetic.
        """
        fn = self._neighbor_fn(self.config.neighbor_capacity_multiplier)
        grid_position = position - self._grid_origin
        neighbors = fn.allocate(grid_position)
        if capacity is None and cell_capacity is None:
            return neighbors
        return _resized(neighbors, grid_position, capacity, cell_capacity)

    def grow(self, neighbors, position, factor: float = 1.5):
        """A list re-allocated on `position` with capacities grown at least `factor`-fold."""
        fresh = self.allocate(position)
        old_cell = neighbors.cell_list_capacity
        grown = lambda old: int(math.ceil(factor * old))  # noqa: E731
        return self.allocate(
            position,
            capacity=max(capacity(fresh), grown(capacity(neighbors))),
            cell_capacity=None if old_cell is None else max(fresh.cell_list_capacity, grown(old_cell)),
        )

    def update(self, neighbors, position):
        """Rebuild the list on new positions with the allocated capacity (jittable)."""
        return neighbors.update(position - self._grid_origin)


def _resized(neighbors, grid_position, slots, cell_slots):
    n = grid_position.shape[0]
    slots = neighbors.max_occupancy if slots is None else min(int(slots), max(n - 1, 1))
    changes = dict(idx=jnp.full((n, slots), n, jnp.int32), max_occupancy=slots)
    if cell_slots is not None and neighbors.cell_list_capacity is not None:
        changes["cell_list_capacity"] = int(cell_slots)
    # dr_threshold = 0: every update is a full rebuild, here into the new capacities.
    return dataclasses.replace(neighbors, **changes).update(grid_position)


def overflowed(neighbors):
    """True (as a JAX bool) if the list or its cell list ran out of capacity."""
    return neighbors.did_buffer_overflow


def capacity(neighbors) -> int:
    """Neighbour slots per particle."""
    return int(neighbors.idx.shape[1])


def cell_capacity(neighbors) -> int:
    """Particles per cell of the underlying cell list (0 without a cell list)."""
    return int(neighbors.cell_list_capacity or 0)


def neighbor_indices(neighbors):
    """[N, K] int32 neighbour indices, padded with N."""
    return neighbors.idx
