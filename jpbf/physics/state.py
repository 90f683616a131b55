"""The three objects a simulation is made of.

* `State`  – what evolves: positions and velocities, plus the per-particle constants that
  travel with them (mass, static flag). A pytree of arrays.
* `Params` – every number one may fit or sweep. A pytree of traced scalars/vectors: new values
  never recompile, `jax.grad` and `jax.vmap` work over it directly.
* `Config` – what fixes shapes, loops and which terms exist. Hashable and static: changing
  it recompiles.

Units are SI throughout; the dimensionless parameters are defined in `Params`' docstring.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from jpbf.physics import kernels


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class State:
    """Particle state.

    Attributes:
      position: [N, dim] positions, in metres.
      velocity: [N, dim] velocities, in m/s (zero for static particles, but for those a
        motion moves: theirs over the last step).
      mass: [N] masses, in kg (fluid and static particles have their own, see `scene`).
      static: [N] bool; static particles push fluid only through the density constraint
        and never move, but where a `[[motion]]` places them.
      step: [] int32, solver steps done (only in scenes with events, gravity keyframes or
        motions, which need the time t = step·dt; None otherwise).
      schedule: `events.Schedule` of the scene's events (None without events); `static` and
        `mass` are then the values the schedule gives for `step`.
      motion_group: [N] int32, each particle's moving group (index into the Params motion
        keys; −1: none), only with `[[motion]]` (None otherwise). See `jpbf.physics.motion`.
      motion_origin: [N, dim] the positions the particles were seeded at, m (or None).
      leaks: [] int32, fluid particles counted entering or crossing an implicit body, summed
        over the steps (`bodies.leak_mask`; only in scenes with bodies, None otherwise).
    """

    position: jax.Array
    velocity: jax.Array
    mass: jax.Array
    static: jax.Array
    step: jax.Array | None = None
    schedule: "object | None" = None
    motion_group: jax.Array | None = None
    motion_origin: jax.Array | None = None
    leaks: jax.Array | None = None

    @property
    def n_particles(self) -> int:
        return self.position.shape[0]

    @property
    def dynamic(self) -> jax.Array:
        """[N] bool, the particles the solver moves."""
        return jnp.logical_not(self.static)


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class Params:
    """Differentiable solver and physics parameters (all traced).

    Attributes:
      dt: time step, s.
      gravity: [dim] acceleration, m/s².
      rest_density: fluid rest density ρ0, kg/m³ (fluid masses are fixed when the scene is
        built, so changing it afterwards makes the fluid expand or contract).
      relaxation: dimensionless constraint relaxation. The ε of λ = −C/(Σ|∇C|² + ε) is
        `relaxation × G0`, where G0 = Σ_k|∇_k C|² of a particle inside the rest lattice: it is
        the fraction by which a full neighbourhood's λ is softened, the same at every
        resolution (G0 scales as 1/h²).
      scorr_k: tensile-instability strength k of s_corr = −k (W(r)/W(Δq))^n, in units of h²
        (λ carries m²; the paper's k = 0.1 was written for h ≈ 1), at dt = `REFERENCE_DT`.
        s_corr moves particles by a distance each step, which acts as an acceleration of
        that distance over dt²: the solver scales k by (dt/REFERENCE_DT)² so that its push
        per unit time, and so the flow, does not change as dt is refined.
      scorr_n: exponent n of s_corr (dimensionless).
      scorr_dq: Δq of s_corr as a fraction of h (dimensionless).
      vorticity: vorticity-confinement ε, in m/s: the confinement acceleration is
        ε (N × ω) with ω in 1/s.
      viscosity: XSPH c (dimensionless) at dt = `REFERENCE_DT`: v_i += c' Σ_j (m_j/ρ0)
        (v_j − v_i) W_ij with c' = c·dt/REFERENCE_DT, so the smoothing per unit time does not
        grow as dt is refined.
      friction: boundary friction of the domain's walls and every implicit body, by
        `Config.friction_law`: ν_b in m²/s ("viscous", v_i −= min(1, ν_b dt/h² φ_b)
        (v_i − v_b)_t) or C_f, dimensionless ("drag", a wall shear stress ρ C_f |u| u;
        `bodies.friction_change`). None (as 0) where a Params predates it.
      gravity_times: [K] s, the times of gravity keyframes (only with `Config.gravity_keys`;
        None otherwise, and `gravity` is then constant). See `events`.
      gravity_values: [K, dim] m/s², the gravity at those times (or None).
      motion_times: [G, K] s, the key times of each moving group (only with `Config.motion`;
        None otherwise). See `jpbf.physics.motion`.
      motion_translation: [G, K, dim] m, each key's translation from where the group was
        seeded.
      motion_rotation: [G, K, 3] (3D; [G, K, 1] in 2D) degrees, each key's rotation about
        the pivot.
      motion_pivot: [G, dim] m, each group's pivot.

    A term whose scene value is 0 is compiled out (`Config.scorr/vorticity/xsph` false): its
    field here then has no effect and a zero gradient. To fit or sweep such a term, build the
    scene with a non-zero value (or set the Config flag) so that it is compiled in.
    """

    dt: jax.Array
    gravity: jax.Array
    rest_density: jax.Array
    relaxation: jax.Array
    scorr_k: jax.Array
    scorr_n: jax.Array
    scorr_dq: jax.Array
    vorticity: jax.Array
    viscosity: jax.Array
    friction: jax.Array | None = None
    gravity_times: jax.Array | None = None
    gravity_values: jax.Array | None = None
    motion_times: jax.Array | None = None
    motion_translation: jax.Array | None = None
    motion_rotation: jax.Array | None = None
    motion_pivot: jax.Array | None = None

    def replace(self, **changes) -> "Params":
        """A copy with some fields changed, cast to this object's dtype."""
        current = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name, value in changes.items():
            if name not in current:
                raise TypeError(f"Params has no field {name!r}")
            current[name] = jnp.asarray(value, dtype=jnp.result_type(current[name]))
        return Params(**current)


# The backends' names, here alone: the scene schema, neighbors and solver take them from here.
NEIGHBOR_BACKENDS = ("auto", "native", "grid", "jax_md")
PAIR_BACKENDS = ("auto", "native", "jax")
NeighborBackend = Literal[NEIGHBOR_BACKENDS]
PairBackend = Literal[PAIR_BACKENDS]


@dataclasses.dataclass(frozen=True)
class Config:
    """Static configuration: fixes array shapes, loop lengths and the terms compiled in.

    Attributes:
      dim: 2 or 3.
      iterations: density-constraint iterations per step.
      kernel_radius: SPH support h, m (also the neighbour cut-off).
      spacing: seeding-lattice spacing, m (sets the rest-lattice constants).
      domain_min: the low corner of the box particles are kept in by collision response, m.
      domain_max: its high corner, m.
      scorr: whether the s_corr term is compiled in at all (a term switched off costs nothing).
      vorticity: whether vorticity confinement is compiled in.
      xsph: whether XSPH viscosity is compiled in.
      has_static: whether the scene has static particles; without them the static masks are
        not built into the step.
      events: whether the scene has `[[events]]` (State then carries `step` and `schedule`).
      gravity_keys: whether gravity follows keyframes (`Params.gravity_times/values`).
      motion: whether static groups follow prescribed motions (`jpbf.physics.motion`).
      unilateral: resist compression only, C = max(ρ/ρ0 − 1, 0) (measured calmer at rest than
        the paper's bilateral C; see experiments/static_boundary.py).
      neighbor_backend: "auto" (the default: the fastest valid backend, `native` on CPU where
        it was built, else `grid`), "native" (compiled C++ cell grid through jax.ffi, CPU
        only), "grid" (own sorted cell grid in JAX) or "jax_md" (the reference); see
        `neighbors.resolve_backend`.
      neighbor_capacity_multiplier: slack of the neighbour list over what allocation measured.
      pair_backend: how the density-constraint iterations run: "auto" (the default: `native`
        on CPU where it was built, else `jax`), "native" (all iterations in one compiled C++
        call through jax.ffi, CPU only) or "jax"; see `solver.resolve_pair_backend`.
      derivatives: which derivatives the compiled calls give (`jpbf.native.autodiff`):
        "reverse" (the default: `grad` and `vjp` by compiled VJPs; `jvp` and `jacfwd`
        raise) or "forward" (`jvp` and `jacfwd` by the pure-JAX JVP; `grad` works too, by
        that JVP transposed, slower). Without compiled calls (pair_backend "jax") both
        modes work either way.
      dtype: "float32" or "float64", used for every floating-point array.
      substeps: each step is `substeps` full PBF steps of dt/substeps (1: off). Against
        tunnelling through thin static walls; see experiments/stability.py.
      max_speed: largest predicted move per (sub)step, in kernel radii: velocities are scaled
        down to at most max_speed·h/dt before prediction (0: no limit, not compiled in).
      walls: "boundary" (the default: the domain's walls count in the density constraint as
        the rest lattice continued beyond them, and fluid is kept half a spacing inside; see
        `walls`) or "projection" (a clip onto the wall planes only).
      bodies: the scene's implicit static bodies (`bodies.Body`: boxes and meshes as distance
        fields; empty: none, and nothing of them is compiled in).
      friction: whether boundary friction (`Params.friction`) is compiled in.
      friction_law: "viscous" (a boundary viscosity ν_b) or "drag" (a wall shear stress
        coefficient C_f); `bodies.friction_change`.
    """

    dim: int
    iterations: int
    kernel_radius: float
    spacing: float
    domain_min: tuple[float, ...]
    domain_max: tuple[float, ...]
    scorr: bool = True
    vorticity: bool = False
    xsph: bool = True
    has_static: bool = False
    events: bool = False
    gravity_keys: bool = False
    motion: bool = False
    unilateral: bool = True
    neighbor_backend: NeighborBackend = "auto"
    neighbor_capacity_multiplier: float = 1.25
    pair_backend: PairBackend = "auto"
    derivatives: Literal["reverse", "forward"] = "reverse"
    dtype: str = "float32"
    substeps: int = 1
    max_speed: float = 0.0
    walls: Literal["boundary", "projection"] = "boundary"
    bodies: tuple = ()
    friction: bool = False
    friction_law: Literal["viscous", "drag"] = "viscous"

    @property
    def jnp_dtype(self):
        return jnp.dtype(self.dtype)

    @property
    def lattice(self) -> "LatticeConstants":
        return lattice_constants(self.dim, self.spacing, self.kernel_radius)


def step_time(params: Params, state: State):
    """t = step·dt of a state (0 for a scene that keeps no step count), with the params a
    (sub)step runs with: the step count is in substeps."""
    if state.step is None:
        return jnp.zeros((), params.dt.dtype)
    return state.step.astype(params.dt.dtype) * params.dt


def frame_time(params: Params, state: State, config: Config):
    """t of a state between steps, from the scene's params, whose dt is the whole step's:
    the state's step count is in substeps of dt/substeps."""
    return step_time(params, state) / config.substeps


@dataclasses.dataclass(frozen=True)
class LatticeConstants:
    """Kernel sums over an infinite cubic lattice (float64), which calibrate the fluid.

    Attributes:
      kernel_sum: S = Σ_j W_poly6(x_j) over lattice points (self included), 1/m^dim. A fluid
        particle of mass ρ0/S sits exactly at ρ0 inside the seeding lattice.
      gradient_norm: G0 = Σ_k |∇_k C_i|² for a particle inside the rest lattice, 1/m².
      neighbors: lattice points strictly inside the kernel radius, self excluded.
    """

    kernel_sum: float
    gradient_norm: float
    neighbors: int


def lattice_points(dim: int, spacing: float, kernel_radius: float) -> np.ndarray:
    """The cubic lattice's points around the origin, one beyond the kernel radius, [M, dim]."""
    reach = int(math.ceil(kernel_radius / spacing)) + 1
    axis = np.arange(-reach, reach + 1, dtype=np.float64) * spacing
    return np.stack(np.meshgrid(*([axis] * dim), indexing="ij"), -1).reshape(-1, dim)


@functools.lru_cache(maxsize=64)
def lattice_constants(dim: int, spacing: float, kernel_radius: float) -> LatticeConstants:
    h = float(kernel_radius)
    r2 = np.sum(lattice_points(dim, spacing, h) ** 2, axis=1)
    inside = r2 < h * h
    kernel_sum = float(np.sum(kernels.poly6_constant(dim, h) * (h * h - r2[inside]) ** 3))
    r = np.sqrt(r2[inside & (r2 > 0)])
    grad = kernels.spiky_gradient_constant(dim, h) * (h - r) ** 2
    volume = 1.0 / kernel_sum
    gradient_norm = float(volume**2 * np.sum(grad**2))
    return LatticeConstants(kernel_sum, gradient_norm, int(np.count_nonzero(inside)) - 1)


def default_params(dim: int, dtype="float32", **overrides) -> Params:
    """Params with jpbf's documented defaults (see docs/scenes.md)."""
    values = dict(PARAM_DEFAULTS, gravity=[0.0, -9.81, 0.0] if dim == 3 else [0.0, -9.81])
    values.update(overrides)
    return Params(**{k: jnp.asarray(v, dtype=dtype) for k, v in values.items()})


# Every scalar Params default, here alone: the scene schema (jpbf.scene.TABLES) uses these.
# relaxation and scorr_k were chosen by measurement (docs/sweeps.md, docs/solver.md).
PARAM_DEFAULTS = dict(
    dt=0.005,
    rest_density=1000.0,
    relaxation=0.1,
    scorr_k=0.01,
    scorr_n=4.0,
    scorr_dq=0.2,
    vorticity=0.0,
    viscosity=0.01,
    friction=0.0,
)
# The step at which s_corr's k and XSPH's c are given (the default dt): at another dt they
# are scaled so that their effect per unit time stays the same (see `Params`).
REFERENCE_DT = 0.005
