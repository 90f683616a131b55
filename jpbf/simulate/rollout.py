"""Rollouts: `lax.scan` over steps, in chunks checked on the host.

Two ways in, in two classes:

* `Rollout` (and so every `Simulator`) – the pure functions: `rollout`, `trajectory`,
  `chunk`, `step`, of (params, state, neighbors), for `jax.grad`, `jax.jacfwd` and
  `jax.vmap`. They return the final neighbour list: check `neighbors.overflowed` on it (a
  truncated list gives wrong results and wrong gradients).
* `Simulator.frames` – the host loop behind `jpbf run`: one compiled chunk per saved frame
  that stops at the step whose neighbour lists overflow, goes on from there with grown
  lists, and a NaN/Inf stopping the run with the step where it first appeared.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Iterator

import jax
import jax.numpy as jnp
import numpy as np

from jpbf import native as native_mod
from jpbf.errors import NeighborOverflowError, NonFiniteError, SimulationError  # noqa: F401 (re-exported)
from jpbf.native.autodiff import clip_gradient  # noqa: F401 (re-exported)
from jpbf.physics import bodies, diagnostics, solver, walls
from jpbf.physics import neighbors as nbr
from jpbf.physics.state import Config, Params, State

# The one list-sizing policy. A host run (`frames`, `jpbf run`, sweeps) starts from
# `allocate_run` and repairs an overflow on the spot (`search.grow`: what overflowed, 1.5×,
# and the chunk redone). A differentiated run (`jpbf.inverse`) cannot grow its lists inside
# the trace: they are sized by forward runs over its horizon (`horizon_capacities`), given
# HEADROOM for parameters away from where they were sized (`allocate_horizon`), and an
# overflow grows them by GROWTH and resumes from the last accepted values.
HEADROOM = 1.5
GROWTH = 1.5


def frame_time(step, dt) -> float:
    """t = step · dt in seconds as the scene gave dt: the float32 dt's shortest decimal (0.004,
    not 0.004000000189989805), so that frame 750 of dt 0.004 is at 3.0 s, not 3.000000142."""
    decimal = float(np.format_float_positional(np.asarray(dt)[()], unique=True, trim="-"))
    return round(int(step) * decimal, 12)


@dataclasses.dataclass(frozen=True)
class Frame:
    """One saved frame, on the host.

    Attributes:
      step: steps done since the start of the run; time = step · dt.
      state: the State (NumPy arrays).
      density: [N] SPH density at the frame's positions, the walls' ghost lattice included.
      density_error_mean: the mean over fluid particles of max(ρ/ρ0 − 1, 0).
      density_error_max: its largest value.
      expansion_mean: see `diagnostics.FrameChecks`.
      number_density: see `diagnostics.FrameChecks`.
      bulk_fraction: see `diagnostics.FrameChecks`.
      leaks: fluid particles inside static regions or sealed pockets (`diagnostics.LeakMap`;
        −1 where not counted).
      neighbor_capacity: the neighbour-list capacity the chunk ran with (a resume reuses it).
      cell_capacity: the cell capacity it ran with (0 for backends without cells).
      reallocations: neighbour re-allocations the chunk needed.
    """

    step: int
    time: float
    state: State
    density: np.ndarray
    density_error_mean: float
    density_error_max: float
    neighbor_capacity: int
    cell_capacity: int
    reallocations: int = 0
    expansion_mean: float = float("nan")
    number_density: float = float("nan")
    bulk_fraction: float = float("nan")
    leaks: int = -1


def _finite(state: State):
    return jnp.all(jnp.isfinite(state.position)) & jnp.all(jnp.isfinite(state.velocity))


class Rollout:
    """The pure, differentiable functions of one `Config`: a step, a rollout, a trajectory,
    a chunk with its frame checks. Every method is a function of (params, state, neighbours)
    to jit, vmap and differentiate; nothing here allocates or repairs neighbour lists (see
    `Simulator`, which adds the host loop)."""

    def __init__(self, config: Config):
        self.config = config
        self.search = nbr.make_search(config)

    def step(self, params: Params, state: State, neighbors):
        return solver.step(params, state, neighbors, self.config, self.search)

    def rollout(
        self,
        params: Params,
        state: State,
        neighbors,
        steps: int,
        checkpoint: bool | str = "step",
        chunk: int | None = None,
        clip=None,
    ):
        """Advance `steps` steps; returns (final state, final neighbour list).

        `checkpoint` bounds reverse-mode memory by recomputing the forward pass:
          None/False – store every intermediate (fastest backward, memory ∝ steps × work);
          "step" (or True) – remat each step: one stored state per step;
          "nested" – remat chunks of `chunk` steps (default √steps) and each step inside
            them: about steps/chunk + chunk stored states, for one more forward pass.
        `clip` (None: off, not compiled in): the gradient flowing back into the state before
        each step is scaled down to a norm of at most `clip` (see `clip_gradient`).
        """

        def body(carry, _):
            state, neighbors = carry
            if clip is not None:
                state = clip_gradient(state, jnp.asarray(clip, state.position.dtype))
            return self.step(params, state, neighbors), None

        carry = (state, neighbors)
        if checkpoint in (None, False, "none"):
            carry, _ = jax.lax.scan(body, carry, None, length=steps)
        elif checkpoint in (True, "step"):
            carry, _ = jax.lax.scan(jax.checkpoint(body), carry, None, length=steps)
        elif checkpoint == "nested":
            chunk = chunk or max(1, int(round(steps**0.5)))
            inner = jax.checkpoint(body)

            @jax.checkpoint
            def outer(carry, _):
                carry, _ = jax.lax.scan(inner, carry, None, length=chunk)
                return carry, None

            chunks, rest = divmod(steps, chunk)
            carry, _ = jax.lax.scan(outer, carry, None, length=chunks)
            if rest:
                carry, _ = jax.lax.scan(inner, carry, None, length=rest)
        else:
            raise ValueError(f"checkpoint must be None, 'step' or 'nested', got {checkpoint!r}")
        return carry

    def trajectory(
        self,
        params: Params,
        state: State,
        neighbors,
        frames: int,
        every: int,
        checkpoint: bool | str = "step",
    ):
        """Positions after each of `frames` chunks of `every` steps: [frames, N, dim].

        Also returns the final neighbour list (check `overflowed` on it). One compiled scan
        over frames, each a checkpointed `rollout`, so memory grows with frames, not steps.
        """

        def frame(carry, _):
            state, neighbors = self.rollout(params, *carry, every, checkpoint=checkpoint)
            return (state, neighbors), state.position

        (state, neighbors), positions = jax.lax.scan(
            jax.checkpoint(frame), (state, neighbors), None, length=frames
        )
        return positions, neighbors

    # -- host loop ---------------------------------------------------------------------

    def chunk(self, params, state, neighbors, first_step, steps: int):
        """`steps` steps and the frame checks after them, pure (jit, vmap it; `frames` runs
        it jitted). Returns (state, neighbours, ρ [N], `diagnostics.FrameChecks`, the first
        step counted from `first_step` whose result was not finite, or −1). The lists are
        not repaired here: test `neighbors.overflowed` on the returned ones. ρ and the
        checks are diagnostics: on the native pair backend no derivative flows through them
        (differentiate `solver.frame_density` for a density with gradients)."""

        def body(carry, k):
            state, neighbors, bad_step = carry
            state, neighbors = self.step(params, state, neighbors)
            bad_step = jnp.where((bad_step < 0) & ~_finite(state), first_step + k + 1, bad_step)
            return (state, neighbors, bad_step), None

        carry = (state, neighbors, jnp.asarray(-1, jnp.int32))
        (state, neighbors, bad_step), _ = jax.lax.scan(
            body, carry, jnp.arange(steps, dtype=jnp.int32)
        )
        rho, checks, neighbors = self._diagnostics_impl(params, state, neighbors)
        return state, neighbors, rho, checks, bad_step

    def held_chunk(self, params, state, neighbors, first_step, count, steps: int):
        """Up to `count` (≤ `steps`, traced: one compilation serves any count) steps that
        stop at the first step whose neighbour lists overflowed, holding the state before
        it, then the frame checks. Returns `chunk`'s five values and `done`, the steps
        taken: where done < count, `state` is after step first_step + done and the lists
        returned are the failed ones (grow them on `state.position` and go on from there).

        For the host loop: under `vmap` the held steps would still be computed (a `cond`
        on a batched flag runs both branches); batches use `chunk`."""

        def advance(carry):
            state, neighbors, bad_step, done, _ = carry
            new_state, new_neighbors = self.step(params, state, neighbors)
            over = nbr.overflowed(new_neighbors)
            # The step ran on truncated lists: keep the state before it.
            state = jax.tree_util.tree_map(
                lambda old, new: jnp.where(over, old, new), state, new_state
            )
            bad = ~over & (bad_step < 0) & ~_finite(state)
            bad_step = jnp.where(bad, first_step + done + 1, bad_step)
            return state, new_neighbors, bad_step, done + (~over).astype(done.dtype), over

        def body(carry, k):
            running = (k < count) & ~carry[4]
            return jax.lax.cond(running, advance, lambda c: c, carry), None

        zero = jnp.asarray(0, jnp.int32)
        carry = (state, neighbors, jnp.asarray(-1, jnp.int32), zero, jnp.asarray(False))
        (state, neighbors, bad_step, done, _), _ = jax.lax.scan(
            body, carry, jnp.arange(steps, dtype=jnp.int32)
        )
        rho, checks, neighbors = self._diagnostics_impl(params, state, neighbors)
        return state, neighbors, rho, checks, bad_step, done

    def _diagnostics_impl(self, params, state, neighbors):
        table = walls.wall_table(self.config.dim, self.config.spacing, self.config.kernel_radius)
        compiled = len(table.offsets) <= native_mod.MAX_WALL_ROWS  # the pass's ghost rows
        if solver.pair_backend(self.config) == "native" and compiled:  # one pass, walls too
            planes = None
            if self.config.bodies:  # counted in the pass, as the density passes count them
                planes = bodies.frame_planes(params, state, self.config)
            idx = None
            if not isinstance(self.search, nbr.NativeSearch):
                neighbors = self.search.update(neighbors, state.position)
                idx = nbr.neighbor_indices(neighbors)
            # With the native search the pass finds the frame's neighbours itself: no list
            # to write or overflow.
            rho, checks = diagnostics.native_frame(
                state.position,
                idx,
                state.mass,
                state.dynamic,
                params.rest_density,
                self.config,
                planes,
            )
            return rho, checks, neighbors
        wall = walls.wall_fraction(state.position, self.config)  # for both: computed once
        if self.config.bodies:
            planes = bodies.frame_planes(params, state, self.config)
            wall = bodies.boundary_terms(state.position, planes, self.config, wall)
        rho, neighbors = solver.frame_density(
            state, neighbors, self.config, self.search, params.rest_density, wall
        )
        checks = diagnostics.frame_checks(
            state.position,
            nbr.neighbor_indices(neighbors),
            rho,
            state.dynamic,
            params.rest_density,
            self.config,
            wall,
        )
        return rho, checks, neighbors


class Simulator(Rollout):
    """The host loop over `Rollout` for one `Config`: neighbour lists allocated and repaired
    on overflow, frames yielded as the run goes; shares compilations across calls.

    Each distinct chunk length (steps per frame) and neighbour capacity compiles once;
    new `Params` values and new states of the same shape never recompile.
    """

    def __init__(self, config: Config, max_reallocations: int = 6):
        super().__init__(config)
        self.max_reallocations = max_reallocations
        self._chunk = jax.jit(self.chunk, static_argnames="steps")
        self._held_chunk = jax.jit(self.held_chunk, static_argnames="steps")
        self._diagnostics = jax.jit(self._diagnostics_impl)

    def allocate(self, state: State, capacity: int | None = None, cell_capacity: int | None = None):
        """A neighbour list for `state` (host side, not jittable)."""
        return self.search.allocate(state.position, capacity, cell_capacity)

    def allocate_run(self, state: State):
        """Lists for a host run (`frames`, `jpbf run`). The native backend gets twice the
        slots the state needs: its passes stop at a row's first padding slot, so a spare
        slot costs only its write and the rows lying farther apart (at 10k particles, 80
        slots against 60 cost a step about 5 %), while a growth recompiles the chunk (about
        a second at 10k particles) when an impact compresses the fluid. Others: `allocate`."""
        neighbors = self.allocate(state)
        if isinstance(self.search, nbr.NativeSearch):
            slots = nbr.capacity(neighbors)
            neighbors = self.allocate(state, min(2 * slots, max(state.n_particles - 1, 1)))
        return neighbors

    def allocate_batch(
        self, states: list[State], capacity: int | None = None, cell_capacity: int | None = None
    ):
        """Lists for every state of a batch, all with the largest capacities any of them needs
        (and at least those given), stacked along a leading axis for `vmap`."""
        fresh = [self.allocate(s) for s in states]
        slots = max([nbr.capacity(f) for f in fresh] + [capacity or 0])
        cells = max([nbr.cell_capacity(f) for f in fresh] + [cell_capacity or 0]) or None
        return stack([self.allocate(s, slots, cells) for s in states])

    def allocate_for(self, params: Params, state: State, steps: int, save_every: int = 50):
        """A neighbour list for `state` big enough for the whole `steps`-step rollout.

        Runs the rollout forward once on the host (repairing overflow as `frames` does) and
        allocates, on the initial state, the largest capacities that run needed. Use it
        before differentiating `rollout`, whose lists cannot grow inside the trace.
        """
        neighbors = self.allocate(state)
        slots, cells = nbr.capacity(neighbors), nbr.cell_capacity(neighbors)
        for frame in self.frames(params, state, steps, save_every, neighbors=neighbors):
            slots, cells = max(slots, frame.neighbor_capacity), max(cells, frame.cell_capacity)
        return self.allocate(state, slots, cells or None)

    def horizon_capacities(self, params: Params, starts, steps: int) -> tuple[int, int]:
        """(slots, cells): the largest capacities the forward runs of `steps` steps from
        each of `starts` (a State or a list of them) needed (`allocate_for`)."""
        starts = starts if isinstance(starts, (list, tuple)) else [starts]
        sized = [self.allocate_for(params, s, steps) for s in starts]
        return max(nbr.capacity(n) for n in sized), max(nbr.cell_capacity(n) for n in sized)

    def allocate_horizon(self, starts, capacities: tuple[int, int], scale: float = HEADROOM):
        """Lists for a differentiated run (whose lists cannot grow inside the trace) from
        each of `starts`: `capacities` (`horizon_capacities`) times `scale`, exactly; one
        list for one State, a stack along a leading axis for a list of them (`vmap`)."""
        slots = int(math.ceil(scale * capacities[0]))
        cells = int(math.ceil(scale * capacities[1])) or None
        if isinstance(starts, (list, tuple)):
            return stack([self.allocate(s, slots, cells) for s in starts])
        return self.allocate(starts, slots, cells)

    def frame_of(
        self, params: Params, state: State, neighbors, step: int, reallocations: int = 0
    ) -> Frame:
        """The diagnostics of a state (used for a run's first frame)."""
        rho, checks, checked = self._diagnostics(params, state, neighbors)
        if bool(nbr.overflowed(checked)):
            raise NeighborOverflowError("neighbour list overflowed on the initial state")
        return self._to_frame(params, state, neighbors, rho, checks, step, reallocations)

    def _to_frame(self, params, state, neighbors, rho, checks, step, reallocations):
        host = jax.tree_util.tree_map(np.asarray, state)
        return Frame(
            step=int(step),
            time=frame_time(step, params.dt),
            state=host,
            density=np.asarray(rho),
            density_error_mean=float(checks.density_error_mean),
            density_error_max=float(checks.density_error_max),
            neighbor_capacity=nbr.capacity(neighbors),
            cell_capacity=nbr.cell_capacity(neighbors),
            reallocations=reallocations,
            expansion_mean=float(checks.expansion_mean),
            number_density=float(checks.number_density),
            bulk_fraction=float(checks.bulk_fraction),
        )

    def frames(
        self,
        params: Params,
        state: State,
        steps: int,
        save_every: int,
        start_step: int = 0,
        neighbors=None,
    ) -> Iterator[Frame]:
        """Advance from `start_step` to `steps`, yielding a Frame every `save_every` steps
        (and at the end). The first frame yielded is the one after the first chunk.

        One compiled chunk serves every frame (the last, shorter one too). A chunk stops at
        the step whose lists overflow; the lists grow on the state before it and the chunk
        goes on from there, so no step is run twice. Each next chunk is dispatched before
        the frame is handed over, so what the caller does with a frame (write it) runs
        while the next one computes."""
        if neighbors is None:
            neighbors = self.allocate_run(state)
        size = min(save_every, steps - start_step)
        step = start_step

        def launch(state, neighbors, first, count):
            return self._held_chunk(
                params,
                state,
                neighbors,
                np.int32(first),  # host scalars: no device dispatch of their own
                np.int32(count),
                steps=size,
            )

        pending = launch(state, neighbors, step, size) if step < steps else None
        while step < steps:
            count, reallocations, first = min(save_every, steps - step), 0, step
            out = pending
            while True:
                held, lists, rho, checks, bad_step, done = out
                done = int(done)  # waits for the chunk
                # Every step taken ran on whole lists, so a NaN it made is the run's own.
                if int(bad_step) >= 0:
                    raise NonFiniteError(int(bad_step), int(bad_step) * float(params.dt))
                if not bool(nbr.overflowed(lists)):
                    break
                reallocations += 1
                if reallocations > self.max_reallocations:
                    raise NeighborOverflowError(
                        f"neighbour list still overflows after {self.max_reallocations} "
                        f"re-allocations at step {first + done} (capacity "
                        f"{nbr.capacity(lists)}); particles are packed far denser than the "
                        "rest lattice"
                    )
                # Grow on the last good state; go on with the steps left (none where only
                # the frame's own density pass overflowed: then only it is redone).
                lists = self.search.grow(lists, held.position, failed=lists)
                first, count = first + done, count - done
                out = launch(held, lists, first, count)
            step = first + count
            state, neighbors = held, lists
            if step < steps:
                pending = launch(state, neighbors, step, min(save_every, steps - step))
            yield self._to_frame(params, state, neighbors, rho, checks, step, reallocations)


def stack(trees):
    """Pytrees of equal structure stacked leaf by leaf along a new leading (batch) axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


@functools.lru_cache(maxsize=16)
def simulator_for(config: Config) -> Simulator:
    """One shared Simulator (and so one set of compilations) per Config."""
    return Simulator(config)
