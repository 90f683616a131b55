"""Neighbour search behind one interface, with overflow made visible.

Backends (`Config.neighbor_backend`):

* `jax_md` – jax-md's cell list and Dense neighbour list; the reference.
* `grid`   – an own sorted cell grid: particles sorted by cell, and each particle's candidates
  read as 3^(dim−1) contiguous runs of the sorted order (a row of three cells along x is one
  run), then compacted into the Dense slots. No per-cell capacity: only a per-row one.
* `native` – the same cell grid in C++ (`jpbf/native`, built at install time), called through
  `jax.ffi` on CPU: a counting sort and a search on all cores. CPU only.
* `auto`   – the default: `native` on CPU where it was built, else `grid` (see
  `resolve_backend`; measured in experiments/bench_step.py).

All return Dense [N, K] index arrays, each row its neighbours first and then padding N (the
native passes stop at the first N, so unused slots cost them nothing), and keep a sticky
overflow flag.

jax-md's lists have static capacities: `allocate` runs on the host and fixes them, `update`
runs inside jit/scan/grad/vmap. Overflow never raises there: it sets a sticky error flag, and
a truncated list silently loses neighbours. `overflowed` reads that flag; the rollout checks it
after each chunk and re-allocates (see `rollout`).

Padded slots hold the index N. Every consumer must mask `idx < N` (JAX clamps the
out-of-range gather to N − 1, which would make the last particle its own neighbour).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jpbf import native
from jpbf.physics.state import NEIGHBOR_BACKENDS, Config


def _jax_md():
    # jax-md pulls in flax, optax and more (seconds of import): only where a simulation starts.
    from jax_md import partition, space

    return partition, space


class _Search:
    """What every backend shares: `grow`, the one repair of an overflowed list.

    A backend has `allocate(position, capacity, cell_capacity)`, `update`, and says which
    capacities a failed list ran out of (`_ran_out`) and, where it knows, the most neighbours
    it needed (`_needed`).
    """

    def grow(self, neighbors, position, failed=None, factor: float = 1.5):
        """A list re-allocated on `position`, each capacity that overflowed grown
        `factor`-fold (and at least the slack over what the failed list needed).

        `failed` is the list that reported the overflow; without it every capacity grows.
        Growing only what overflowed matters: cell capacity multiplies every particle's
        candidate count.
        """
        slots_ran_out, cells_ran_out = (True, True) if failed is None else self._ran_out(failed)
        needed = 0 if failed is None else self._needed(failed)
        fresh = self.allocate(position)
        grown = lambda old, yes: int(math.ceil(factor * old)) if yes else old  # noqa: E731
        slack = int(math.ceil(self.config.neighbor_capacity_multiplier * needed))
        cells = neighbors.cell_list_capacity
        return self.allocate(
            position,
            capacity=max(capacity(fresh), slack, grown(capacity(neighbors), slots_ran_out)),
            cell_capacity=None
            if cells is None
            else max(fresh.cell_list_capacity, grown(cells, cells_ran_out)),
        )

    def _needed(self, failed) -> int:
        return 0


@dataclasses.dataclass(frozen=True)
class NeighborSearch(_Search):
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

    def _ran_out(self, failed):
        """(slots, cells) that overflowed, from jax-md's error code."""
        partition, _ = _jax_md()
        code = int(failed.error.code)
        return (
            bool(code & partition.PartitionErrorCode.NEIGHBOR_LIST_OVERFLOW),
            bool(code & partition.PartitionErrorCode.CELL_LIST_OVERFLOW),
        )

    def update(self, neighbors, position):
        """Rebuild the list on new positions with the allocated capacity (jittable)."""
        return neighbors.update(position - self._grid_origin)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["idx", "slots_overflowed", "rows_overflowed"],
    meta_fields=["row_capacity"],
)
@dataclasses.dataclass(frozen=True)
class GridNeighbors:
    """Dense neighbour list of the `grid` backend.

    Attributes:
      idx: [N, K] neighbour indices, padded with N.
      slots_overflowed: a particle had more than K neighbours (sticky).
      rows_overflowed: a row of three cells held more than `row_capacity` particles (sticky).
      row_capacity: candidate slots per row (static).
    """

    idx: jax.Array
    slots_overflowed: jax.Array
    rows_overflowed: jax.Array
    row_capacity: int

    # The names jax-md's NeighborList uses, so the helpers below serve both backends.
    @property
    def did_buffer_overflow(self):
        return self.slots_overflowed | self.rows_overflowed

    @property
    def cell_list_capacity(self):
        return self.row_capacity


@dataclasses.dataclass(frozen=True)
class GridSearch(_Search):
    """The `grid` backend. Cells are at least h wide, so 3^dim cells hold every neighbour."""

    config: Config

    @property
    def _cells(self):
        return _cell_grid(self.config)

    def _cell_coordinates(self, position):
        counts, size = self._cells
        lo = jnp.asarray(self.config.domain_min, position.dtype)
        cell = jnp.floor((position - lo) / jnp.asarray(size, position.dtype)).astype(jnp.int32)
        return jnp.clip(cell, 0, jnp.asarray(counts - 1, jnp.int32))

    def _rows(self, position):
        """Sorted order and, per particle, the [start, end) of each of its candidate rows."""
        counts, _ = self._cells
        dim = self.config.dim
        cell = self._cell_coordinates(position)
        strides = np.cumprod(np.concatenate([[1], counts[:-1]])).astype(np.int32)
        linear = jnp.sum(cell * jnp.asarray(strides), axis=1)
        order = jnp.argsort(linear, stable=True).astype(jnp.int32)
        n_cells = int(np.prod(counts))
        cell_start = jnp.searchsorted(
            linear[order], jnp.arange(n_cells + 1, dtype=jnp.int32)
        ).astype(jnp.int32)
        x_lo = jnp.maximum(cell[:, 0] - 1, 0)
        x_hi = jnp.minimum(cell[:, 0] + 1, counts[0] - 1)
        starts, ends = [], []
        for offset in itertools.product((-1, 0, 1), repeat=dim - 1):
            other = cell[:, 1:] + jnp.asarray(offset, jnp.int32)
            inside = jnp.all((other >= 0) & (other < jnp.asarray(counts[1:], jnp.int32)), axis=1)
            base = jnp.sum(jnp.clip(other, 0, None) * jnp.asarray(strides[1:]), axis=1)
            start = cell_start[base + x_lo]
            end = cell_start[base + x_hi + 1]
            starts.append(start)
            ends.append(jnp.where(inside, end, start))
        return order, jnp.stack(starts, 1), jnp.stack(ends, 1)

    def _build(self, position, slots: int, row_capacity: int):
        n = position.shape[0]
        h2 = self.config.kernel_radius**2
        order, starts, ends = self._rows(position)
        k = jnp.arange(row_capacity, dtype=jnp.int32)
        sorted_slot = starts[:, :, None] + k  # [N, rows, R]
        in_row = sorted_slot < ends[:, :, None]
        candidate = order[jnp.minimum(sorted_slot, n - 1)].reshape(n, -1)
        in_row = in_row.reshape(n, -1)
        d2 = sum(
            (position[:, d : d + 1] - position[candidate, d]) ** 2 for d in range(self.config.dim)
        )
        me = jnp.arange(n, dtype=jnp.int32)[:, None]
        is_neighbor = in_row & (d2 < h2) & (candidate != me)
        count = _running_count(is_neighbor)  # [N, C], non-decreasing along each row
        # Compaction by gathers, not scatters: slot k holds the first candidate whose running
        # count reaches k + 1, found by binary search in each row (XLA CPU scatters are slow).
        targets = jnp.arange(1, slots + 1, dtype=jnp.int32)
        column = jax.vmap(lambda row: jnp.searchsorted(row, targets, side="left"))(count)
        filled = targets[None, :] <= count[:, -1:]
        column = jnp.minimum(column, candidate.shape[1] - 1)
        idx = jnp.where(filled, jnp.take_along_axis(candidate, column, axis=1), n).astype(jnp.int32)
        slots_overflowed = jnp.any(count[:, -1] > slots)
        rows_overflowed = jnp.any(ends - starts > row_capacity)
        return idx, slots_overflowed, rows_overflowed

    def allocate(self, position, capacity: int | None = None, cell_capacity: int | None = None):
        """Host-side allocation: capacities measured on `position` times the slack."""
        position = jnp.asarray(position)
        n = position.shape[0]
        multiplier = self.config.neighbor_capacity_multiplier
        if cell_capacity is None:
            _, starts, ends = jax.jit(self._rows)(position)
            cell_capacity = max(1, int(math.ceil(multiplier * int(jnp.max(ends - starts)))))
        if capacity is None:
            widest = (3 ** (self.config.dim - 1)) * int(cell_capacity)
            idx, _, _ = jax.jit(self._build, static_argnums=(1, 2))(
                position, widest, int(cell_capacity)
            )
            measured = int(jnp.max(jnp.sum(idx < n, axis=1)))
            capacity = max(1, int(math.ceil(multiplier * measured)))
        capacity = min(int(capacity), max(n - 1, 1))
        return self.update(
            GridNeighbors(
                jnp.zeros((n, capacity), jnp.int32),
                jnp.asarray(False),
                jnp.asarray(False),
                int(cell_capacity),
            ),
            position,
        )

    def update(self, neighbors: GridNeighbors, position):
        """Rebuild on new positions with the allocated capacities (jittable)."""
        idx, slots_over, rows_over = self._build(
            position, neighbors.idx.shape[1], neighbors.row_capacity
        )
        return GridNeighbors(
            idx,
            neighbors.slots_overflowed | slots_over,
            neighbors.rows_overflowed | rows_over,
            neighbors.row_capacity,
        )

    def _ran_out(self, failed: GridNeighbors):
        return bool(failed.slots_overflowed), bool(failed.rows_overflowed)


def _cell_grid(config: Config, per_radius: int = 1):
    """Cell counts and sizes covering the domain, cells at least h/per_radius wide."""
    extent = np.asarray(config.domain_max, float) - np.asarray(config.domain_min, float)
    # Cells a hair wider than h (per_radius 1), so float rounding of a cell index can never
    # put a pair closer than h two cells apart.
    width = config.kernel_radius / per_radius * (1 + 1e-4)
    counts = np.maximum(np.floor(extent / width).astype(int), 1)
    return counts, extent / counts


# Cells of the native search, per kernel radius. It works with any cell size (each particle
# reads the cells its reach touches); h/2 reads about half the candidates of h but as 25
# shorter runs instead of 9, and measured no faster (10k and 48.5k, 20 searches in one
# scan, best of 5, twice each), so cells of h, 8× fewer of them. (At most 3 per radius: the
# library has room for 64 rows of cells per particle.)
_NATIVE_CELLS_PER_RADIUS = 1


def native_cell_grid(config: Config):
    """(cell counts, cell sizes) of the native search, from the domain's minimum corner."""
    return _cell_grid(config, _NATIVE_CELLS_PER_RADIUS)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["idx", "overflowed", "max_count"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class NativeNeighbors:
    """Dense neighbour list of the `native` backend.

    Attributes:
      idx: [N, K] neighbour indices, padded with N.
      overflowed: a particle had more than K neighbours (sticky).
      max_count: the most neighbours any particle had over all updates (sticky), so that
        `grow` can size the repaired list from what the failed run needed.
    """

    idx: jax.Array
    overflowed: jax.Array
    max_count: jax.Array

    @property
    def did_buffer_overflow(self):
        return self.overflowed

    @property
    def cell_list_capacity(self):
        return None  # no per-cell or per-row capacity: only the K slots


@dataclasses.dataclass(frozen=True)
class NativeSearch(_Search):
    """The `native` backend: the `grid` backend's cells, searched by compiled code."""

    config: Config

    def _search(self, position, slots: int):
        counts, size = native_cell_grid(self.config)
        # Indices carry no gradient, and the FFI call has no derivative rule.
        position = jax.lax.stop_gradient(position)
        return native.search(
            position, slots, self.config.domain_min, size, counts, self.config.kernel_radius**2
        )

    def allocate(self, position, capacity: int | None = None, cell_capacity: int | None = None):
        """Host-side allocation: K measured on `position` times the slack (no cell capacity)."""
        position = jnp.asarray(position)
        n = position.shape[0]
        if capacity is None:
            _, most = self._search(position, 1)
            capacity = max(1, int(math.ceil(self.config.neighbor_capacity_multiplier * int(most))))
        capacity = min(int(capacity), max(n - 1, 1))
        empty = NativeNeighbors(
            jnp.zeros((n, capacity), jnp.int32), jnp.asarray(False), jnp.asarray(0, jnp.int32)
        )
        return self.update(empty, position)

    def update(self, neighbors: NativeNeighbors, position):
        """Rebuild on new positions with the allocated K (jittable, vmappable)."""
        idx, most = self._search(position, neighbors.idx.shape[-1])
        return NativeNeighbors(
            idx,
            neighbors.overflowed | (most > idx.shape[-1]),
            jnp.maximum(neighbors.max_count, most),
        )

    def _ran_out(self, failed: NativeNeighbors):
        return True, False  # only the K slots can run out

    def _needed(self, failed: NativeNeighbors) -> int:
        return int(np.max(failed.max_count))  # the most neighbours the failed list saw


def _running_count(mask, block: int = 16):
    """Inclusive running count along axis 1, as int32, in blocks: a cumsum within blocks of
    16 and one over the block totals (measured 2× faster than `associative_scan` here, and
    faster than one plain cumsum, which XLA CPU lowers to a reduce-window)."""
    n, width = mask.shape
    pad = (-width) % block
    counts = jnp.pad(mask.astype(jnp.int32), ((0, 0), (0, pad))).reshape(n, -1, block)
    inner = jnp.cumsum(counts, axis=2)
    totals = inner[:, :, -1]
    before = jnp.cumsum(totals, axis=1) - totals
    return (inner + before[:, :, None]).reshape(n, -1)[:, :width]


BACKENDS = NEIGHBOR_BACKENDS


def resolve_backend(name: str, platform: str | None = None) -> str:
    """The neighbour backend `name` stands for on `platform` (default: JAX's default backend):
    "auto" is `native` on CPU where it was built (measured faster than `grid` at every size in
    experiments/bench_step.py), else `grid`."""
    return native.resolve(name, BACKENDS, "grid", "neighbour", platform)


def make_search(config: Config):
    """The neighbour search of `config.neighbor_backend`."""
    backend = resolve_backend(config.neighbor_backend)
    if backend == "native":
        return NativeSearch(config)
    if backend == "grid":
        return GridSearch(config)
    return NeighborSearch(config)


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
