"""One PBF step (Macklin & Müller 2013, Algorithm 1) as pure functions.

Notation: i is a particle, j one of its neighbours (the slots of a Dense neighbour list),
V_j = m_j/ρ0 a neighbour's volume, W the poly6 kernel, ∇W the spiky gradient, all at
x_ij = x_i − x_j. With masses (the paper writes unit mass):

    ρ_i   = m_i W(0) + Σ_j m_j W_ij
    C_i   = ρ_i/ρ0 − 1               (unilateral, the default: max(ρ_i/ρ0 − 1, 0))
    ∇_i C_i = (1/ρ0) Σ_j m_j ∇W_ij,   ∇_j C_i = −(m_j/ρ0) ∇W_ij   (static j: immovable, dropped)
    λ_i   = −C_i / (Σ_k |∇_k C_i|² + ε)                           (static i: no constraint, λ = 0)
    Δp_i  = (1/ρ0) Σ_j (m_j λ_i + m_i λ_j + m_j s_corr,ij) ∇W_ij
    s_corr,ij = −k h² (W_ij / W(Δq h))^n

Static particles are entries of the same arrays: they count in every density and in ∇_i C_i,
so fluid is pushed away from them, but they carry no constraint and never move.

The domain's walls (`Config.walls = "boundary"`) add the rest lattice beyond them in closed
form (`walls.wall_fraction`): φ_i to ρ_i/ρ0, ∇φ_i to ∇_i C_i and λ_i ∇φ_i to Δp_i. Implicit
bodies (`Config.bodies`) do the same through each particle's boundary plane for the step
(`bodies.contact_planes`), which also keeps fluid outside them after every iteration.

s_corr and XSPH act once per step: their coefficients are scaled by (dt/REFERENCE_DT)² and
dt/REFERENCE_DT, so that refining dt converges (`Params`).

Neighbour coordinates are gathered as scalar columns ([N+1] arrays, one per axis) rather
than [N, K, dim] rows (2.3× faster on CPU), and each iteration computes the pair
geometry once for both λ and Δp.

On CPU (`Config.pair_backend`, default "auto") the constraint iterations, XSPH and the frame
density run as compiled C++ (jpbf/native/passes.cc, xsph.cc, frame.cc; 4–5× faster per
step): the same formulas in the same precision. The pure-JAX functions here remain the
reference. The compiled calls take their derivatives as `jpbf.native.autodiff` says: the
iterations and XSPH by compiled VJPs of their own (reverse mode, checked against the
pure-JAX VJP and central differences) or, with `Config.derivatives = "forward"`, by the
pure-JAX JVP; the frame density and the passes with bodies by the pure-JAX JVP in both modes.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jpbf.native import autodiff
from jpbf.physics import bodies, events, kernels, motion, walls
from jpbf.physics.neighbors import neighbor_indices
from jpbf.physics.state import PAIR_BACKENDS, REFERENCE_DT, Config, Params, State

# Distances below this fraction of h count as coincident (direction undefined, gradient 0).
_COINCIDENT = 1e-6


class PairGeometry(NamedTuple):
    """Per-slot geometry of a neighbour list at one set of positions.

    Attributes:
      j: [N, K] neighbour index, clamped into range (use with `valid`).
      valid: [N, K] bool, a real neighbour (not padding).
      w: [N, K] poly6 W(x_ij); 0 on padding and outside the support.
      grad: dim arrays [N, K], components of the spiky ∇W(x_ij); 0 on padding.
    """

    j: jax.Array
    valid: jax.Array
    w: jax.Array
    grad: tuple


def _columns(values):
    """[N, dim] → dim columns of length N+1 (the extra entry serves padded slots)."""
    padded = jnp.concatenate([values, jnp.zeros((1, values.shape[1]), values.dtype)])
    return tuple(padded[:, d] for d in range(values.shape[1]))


def _coincident_direction(i, j, dim):
    """A unit vector for a pair at r = 0, where the kernel gradient has no direction.

    Taken from a hash of the unordered pair and flipped for (j, i), so the push stays
    antisymmetric (momentum is kept) and coincident particles separate deterministically.
    """
    lo, hi = jnp.minimum(i, j).astype(jnp.float32), jnp.maximum(i, j).astype(jnp.float32)
    u = jnp.sin(lo * 12.9898 + hi * 78.233) * 43758.5453
    u = u - jnp.floor(u)
    sign = jnp.where(i < j, 1.0, -1.0)
    angle = 2.0 * jnp.pi * u
    if dim == 2:
        return (sign * jnp.cos(angle), sign * jnp.sin(angle))
    v = jnp.sin(lo * 39.3468 + hi * 11.1353) * 23421.6313
    z = 2.0 * (v - jnp.floor(v)) - 1.0
    ring = jnp.sqrt(jnp.maximum(1.0 - z * z, 0.0))
    return (sign * ring * jnp.cos(angle), sign * ring * jnp.sin(angle), sign * z)


def pair_geometry(position, idx, config: Config) -> PairGeometry:
    """Kernel values and gradients for every neighbour slot."""
    h = config.kernel_radius
    n = position.shape[0]
    valid = idx < n
    j = jnp.minimum(idx, n)
    cols = _columns(position)
    dx = tuple(position[:, d : d + 1] - cols[d][j] for d in range(config.dim))
    r2 = sum(c * c for c in dx)
    r2 = jnp.where(valid, r2, h * h)  # padding sits on the support's edge: W = ∇W = 0
    tiny = _COINCIDENT * h
    r = kernels.safe_distance(r2, tiny)
    w = kernels.poly6(r2, h, config.dim)
    scale = kernels.spiky_gradient_scale(r, h, config.dim)
    apart = r2 > tiny * tiny
    coincident = valid & ~apart
    # At r → 0 the spiky gradient keeps its full magnitude c h²: give it a direction. The
    # direction's hash (sines and cosines a slot) is computed only where some pair is
    # coincident: on every slot it was most of a small scene's gradient.
    magnitude = -kernels.spiky_gradient_constant(config.dim, h) * h * h

    def fallback():
        i = jnp.arange(n, dtype=idx.dtype)[:, None]
        return tuple(
            jnp.where(coincident, magnitude * f, 0.0).astype(position.dtype)
            for f in _coincident_direction(i, j, config.dim)
        )

    def none():
        return tuple(jnp.zeros(idx.shape, position.dtype) for _ in range(config.dim))

    fallback = jax.lax.cond(autodiff.any_in_batch(coincident), fallback, none)
    grad = tuple(
        jnp.where(apart, scale * c, f).astype(position.dtype) for c, f in zip(dx, fallback)
    )
    return PairGeometry(j=j, valid=valid, w=w, grad=grad)


def _padded(values):
    """[N] → [N+1] with a zero for padded slots."""
    return jnp.concatenate([values, jnp.zeros((1,), values.dtype)])


def density(geometry: PairGeometry, mass, config: Config):
    """SPH density ρ_i = m_i W(0) + Σ_j m_j W_ij, every neighbour counted (static too)."""
    h = config.kernel_radius
    self_term = mass * kernels.poly6(0.0, h, config.dim)
    return self_term + jnp.sum(_padded(mass)[geometry.j] * geometry.w, axis=1)


def constraint_multiplier(geometry, rho, mass, dynamic, params: Params, config: Config, wall=None):
    """λ_i = −C_i / (Σ_k |∇_k C_i|² + ε) for dynamic particles, 0 for static ones.

    `wall` is (φ [N], ∇φ [N, dim]) of `walls.wall_fraction`, or None without boundary walls.
    """
    rho0 = params.rest_density
    volume_j = _padded(mass)[geometry.j] / rho0
    grad_i = [jnp.sum(volume_j * g, axis=1) for g in geometry.grad]
    if wall is not None:
        grad_i = [g + wall[1][:, d] for d, g in enumerate(grad_i)]
    norm_sq_j = volume_j * volume_j * sum(g * g for g in geometry.grad)
    if config.has_static:
        norm_sq_j = jnp.where(_padded(dynamic)[geometry.j], norm_sq_j, 0.0)
    denominator = sum(g * g for g in grad_i) + jnp.sum(norm_sq_j, axis=1)
    denominator = denominator + params.relaxation * config.lattice.gradient_norm
    constraint = rho / rho0 - 1.0
    if wall is not None:
        constraint = constraint + wall[0]
    if config.unilateral:
        # Only compression is resisted: an under-dense free surface is not pulled together.
        constraint = jnp.maximum(constraint, 0.0)
    # A lone particle with ε = 0 has a zero denominator: no constraint to enforce.
    safe = denominator > 0
    lam = jnp.where(safe, -constraint / jnp.where(safe, denominator, 1.0), 0.0)
    if config.has_static:
        lam = jnp.where(dynamic, lam, 0.0)
    return lam


def scorr_strength(params: Params):
    """k of s_corr at this dt: k (dt/REFERENCE_DT)², a push of fixed size per unit time."""
    return params.scorr_k * (params.dt / REFERENCE_DT) ** 2


def xsph_strength(params: Params):
    """XSPH c at this dt: c dt/REFERENCE_DT, a smoothing of fixed rate per unit time."""
    return params.viscosity * (params.dt / REFERENCE_DT)


def tensile_correction(geometry: PairGeometry, params: Params, config: Config):
    """s_corr,ij = −k h² (W_ij / W(Δq h))^n (artificial pressure, paper eq. 13), with k
    scaled to the step (`scorr_strength`)."""
    h = config.kernel_radius
    w_dq = kernels.poly6((params.scorr_dq * h) ** 2, h, config.dim)
    ratio = geometry.w / w_dq
    # ratio^n written so that its derivative in n stays finite where W = 0.
    positive = ratio > 0
    log_ratio = jnp.log(jnp.where(positive, ratio, 1.0))
    power = jnp.where(positive, jnp.exp(params.scorr_n * log_ratio), 0.0)
    return -scorr_strength(params) * h * h * power


def position_correction(geometry, lam, mass, dynamic, params: Params, config: Config, wall=None):
    """Δp_i = (1/ρ0) Σ_j (m_j λ_i + m_i λ_j + m_j s_corr) ∇W_ij (+ λ_i ∇φ_i from the walls),
    zero for static i."""
    mass_j = _padded(mass)[geometry.j]
    coefficient = mass_j * lam[:, None] + mass[:, None] * _padded(lam)[geometry.j]
    if config.scorr:
        coefficient = coefficient + mass_j * tensile_correction(geometry, params, config)
    coefficient = coefficient / params.rest_density
    delta = jnp.stack([jnp.sum(coefficient * g, axis=1) for g in geometry.grad], axis=1)
    if wall is not None:
        delta = delta + lam[:, None] * wall[1]
    if config.has_static:
        delta = jnp.where(dynamic[:, None], delta, 0.0)
    return delta


def collide_box(position, config: Config, dynamic=None):
    """Project dynamic positions into the domain box, `walls.margin` inside its planes
    (inelastic: the normal velocity is lost). Static particles (`dynamic` false) stay put."""
    margin = walls.margin(config)
    lo = jnp.asarray(config.domain_min, position.dtype) + margin
    hi = jnp.asarray(config.domain_max, position.dtype) - margin
    clipped = jnp.clip(position, lo, hi)
    if dynamic is None or not config.has_static:
        return clipped
    return jnp.where(dynamic[:, None], clipped, position)


def boundary_walls(position, config: Config):
    """(φ, ∇φ) of the domain's walls at `position`, or None with projection walls."""
    if config.walls != "boundary":
        return None
    return walls.wall_fraction(position, config)


def _cross(a, b, dim):
    """a × b for tuples of components; in 2D the z-component of the cross product."""
    if dim == 2:
        return a[0] * b[1] - a[1] * b[0]
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def vorticity_confinement(geometry, velocity, mass, dynamic, params: Params, config: Config):
    """Acceleration ε (N × ω), ω_i = Σ_j V_j ∇W_ij × v_ij, N = η/|η|, η = ∇|ω| (paper §5).

    Over fluid neighbours only, as XSPH: a static neighbour's v = 0 would make every wall a
    no-slip source of vorticity, which the confinement then amplifies along the wall.
    """
    dim = config.dim
    volume_j = _padded(mass)[geometry.j] / params.rest_density
    if config.has_static:
        volume_j = jnp.where(_padded(dynamic)[geometry.j], volume_j, 0.0)
    cols = _columns(velocity)
    v_ij = tuple(cols[d][geometry.j] - velocity[:, d : d + 1] for d in range(dim))
    curl = _cross(geometry.grad, v_ij, dim)
    if dim == 2:
        omega = jnp.sum(volume_j * curl, axis=1)
        omega_norm = jnp.abs(omega)
    else:
        omega = jnp.stack([jnp.sum(volume_j * c, axis=1) for c in curl], axis=1)
        # tiny > 0: |ω| at ω = 0 (fluid at rest) must have a finite derivative.
        omega_norm = kernels.safe_distance(jnp.sum(omega * omega, axis=1), 1e-6)
    d_norm = _padded(omega_norm)[geometry.j] - omega_norm[:, None]
    eta = [jnp.sum(volume_j * d_norm * g, axis=1) for g in geometry.grad]
    eta_norm = kernels.safe_distance(sum(e * e for e in eta), 1e-12)
    normal = [e / eta_norm for e in eta]
    if dim == 2:
        force = (normal[1] * omega, -normal[0] * omega)
    else:
        force = _cross(normal, tuple(omega[:, d] for d in range(3)), 3)
    return params.vorticity * jnp.stack(force, axis=1)


def xsph_viscosity(geometry, velocity, mass, dynamic, params: Params, config: Config):
    """Velocity change c Σ_j V_j (v_j − v_i) W_ij over fluid neighbours (paper eq. 17).

    Static neighbours are left out: they would act as a no-slip wall.
    """
    weight = _padded(mass)[geometry.j] / params.rest_density * geometry.w
    if config.has_static:
        weight = jnp.where(_padded(dynamic)[geometry.j], weight, 0.0)
    cols = _columns(velocity)
    delta = [
        jnp.sum(weight * (cols[d][geometry.j] - velocity[:, d : d + 1]), axis=1)
        for d in range(config.dim)
    ]
    return xsph_strength(params) * jnp.stack(delta, axis=1)


def _only_dynamic(values, state: State, config: Config):
    if config.has_static:
        return jnp.where(state.dynamic[:, None], values, 0.0)
    return values


def limit_speed(velocity, params: Params, config: Config):
    """Scale velocities down to at most max_speed·h/dt: a particle predicted to jump further
    than a thin wall's thickness lands behind it and is pushed on through (tunnelling)."""
    limit = config.max_speed * config.kernel_radius / params.dt
    speed_sq = jnp.sum(velocity * velocity, axis=1, keepdims=True)
    tiny = jnp.finfo(velocity.dtype).tiny  # at rest: scale 1, finite gradient
    return velocity * jnp.minimum(1.0, limit * jax.lax.rsqrt(jnp.maximum(speed_sq, tiny)))


def predict(state: State, params: Params, config: Config):
    """Apply gravity and predict x* = x + dt v, projected into the box (static stay put)."""
    velocity = state.velocity + params.dt * events.gravity(params, state, config)
    if config.max_speed > 0:
        velocity = limit_speed(velocity, params, config)
    velocity = _only_dynamic(velocity, state, config)
    return collide_box(state.position + params.dt * velocity, config, fluid_mask(state, config))


def solve_density(predicted, idx, state: State, params: Params, config: Config, planes=None):
    """`config.iterations` Jacobi passes of the density constraint on x*.

    On the `native` pair backend the passes run as one compiled call (jpbf/native/passes.cc),
    differentiated in reverse mode by a compiled VJP, or (`Config.derivatives = "forward"`)
    in forward mode through the pure-JAX passes below (`_native_density_passes`). With
    bodies (`planes`, a `bodies.Planes`) the compiled call takes the planes too, and its
    derivatives are the pure-JAX passes'.
    """
    dynamic = fluid_mask(state, config)
    if planes is not None:
        packed = planes.packed()
        if pair_backend(config) == "native":
            return _native_body_passes(config, predicted, idx, state.mass, dynamic, params, packed)
        return body_passes(config, predicted, idx, state.mass, dynamic, params, packed)
    if pair_backend(config) == "native":
        return _native_density_passes(config, predicted, idx, state.mass, dynamic, params)
    return density_passes(config, predicted, idx, state.mass, dynamic, params)


def density_passes(config: Config, predicted, idx, mass, dynamic, params: Params, planes=None):
    """The constraint iterations in pure JAX: the reference, and the native path's derivative.
    `planes`: [N, dim + 1] boundary planes of bodies (`bodies.Planes.packed`), or None."""
    if planes is not None:
        planes = bodies.Planes.unpacked(planes)

    def iteration(_, position):
        geometry = pair_geometry(position, idx, config)
        wall = boundary_walls(position, config)
        if planes is not None:
            wall = bodies.boundary_terms(position, planes, config, wall)
        rho = density(geometry, mass, config)
        lam = constraint_multiplier(geometry, rho, mass, dynamic, params, config, wall)
        delta = position_correction(geometry, lam, mass, dynamic, params, config, wall)
        position = position + delta
        if planes is not None:
            position = bodies.collide(position, planes, config, dynamic)
        return collide_box(position, config, dynamic)

    return jax.lax.fori_loop(0, config.iterations, iteration, predicted)


def body_passes(config: Config, predicted, idx, mass, dynamic, params: Params, planes):
    """`density_passes` with bodies' planes (an argument of its own, for the custom JVP)."""
    return density_passes(config, predicted, idx, mass, dynamic, params, planes)


def fluid_mask(state: State, config: Config):
    """[N] bool, the particles the constraint moves: `state.dynamic`, or all of them in a
    scene without static particles (whose masks are then compiled out: every function here
    takes this array and applies it only where `config.has_static`)."""
    return state.dynamic if config.has_static else jnp.ones(state.mass.shape, bool)


@functools.lru_cache(maxsize=None)
def pair_backend(config: Config) -> str:
    """`config.pair_backend` resolved on this platform, once per Config."""
    return resolve_pair_backend(config.pair_backend)


def resolve_pair_backend(name: str, platform: str | None = None) -> str:
    """The pair backend `name` stands for: "auto" is `native` on CPU where it was built
    (measured faster in experiments/bench_step.py), else `jax`."""
    from jpbf import native

    return native.resolve(name, PAIR_BACKENDS, "jax", "pair", platform)


def _native_params(params: Params, config: Config, dtype):
    epsilon = params.relaxation * config.lattice.gradient_norm
    return jnp.stack(
        [params.rest_density, epsilon, scorr_strength(params), params.scorr_n, params.scorr_dq]
    ).astype(dtype)


def _native_solve_arguments(config: Config, predicted, idx, mass, dynamic, params: Params):
    """The arrays a compiled density solve takes: the flags as bytes, the parameters packed."""
    return (
        predicted,
        idx,
        mass,
        dynamic.astype(jnp.int8),
        _native_params(params, config, predicted.dtype),
    )


def _compiled_density_passes(config: Config, predicted, idx, mass, dynamic, params: Params):
    from jpbf import native

    return native.density_solve(
        *_native_solve_arguments(config, predicted, idx, mass, dynamic, params),
        **_native_solve_keywords(config),
    )


def _native_walls(config: Config):
    """The wall table as the compiled passes take it (None: projection walls)."""
    if config.walls != "boundary":
        return None
    table = walls.wall_table(config.dim, config.spacing, config.kernel_radius)
    return dict(
        margin=walls.margin(config),
        scale=table.scale,
        offsets=table.offsets,
        planes=table.plane_terms,
    )


def _compiled_body_passes(config: Config, predicted, idx, mass, dynamic, params, planes):
    from jpbf import native

    table = walls.wall_table(config.dim, config.spacing, config.kernel_radius)
    keywords = _native_solve_keywords(config)
    keywords["walls"] = dict(
        margin=walls.margin(config),
        scale=table.scale,
        offsets=table.offsets,
        planes=table.plane_terms,
    )
    return native.density_solve_bodies(
        *_native_solve_arguments(config, predicted, idx, mass, dynamic, params),
        planes,
        **keywords,
        wall_density=config.walls == "boundary",
        body_margin=bodies.body_margin(config),
        plane_roles=bodies.plane_roles(config),
    )


def _native_solve_keywords(config: Config) -> dict:
    return dict(
        iterations=config.iterations,
        h=config.kernel_radius,
        lo=config.domain_min,
        hi=config.domain_max,
        unilateral=config.unilateral,
        scorr=config.scorr,
        walls=_native_walls(config),
    )


def _passes_vjp_body(
    config: Config, wanted, predicted, idx, mass, dynamic, params, kept, cotangent
):
    """(cotangents of predicted, mass, params) by the compiled VJP, from what the forward
    call `kept`; the masses' and the parameters' are zeros where `wanted` says they are not
    used (their pair terms are a sixth of the VJP's time)."""
    from jpbf import native

    coefficients, unpack = jax.vjp(lambda p: _native_params(p, config, predicted.dtype), params)
    _, mass_wanted, params_wanted = wanted
    predicted_bar, mass_bar, coefficients_bar = native.density_solve_vjp(
        idx,
        mass,
        dynamic.astype(jnp.int8),
        coefficients,
        cotangent,
        kept,
        mass_cotangent=mass_wanted,
        params_cotangent=params_wanted,
        **_native_solve_keywords(config),
    )
    return predicted_bar, mass_bar, unpack(coefficients_bar)[0]


def _compiled_kept_passes(config: Config, predicted, idx, mass, dynamic, params: Params):
    """The compiled passes, also returning what their VJP needs (passes.cc's kept arrays)."""
    from jpbf import native

    return native.density_solve_residuals(
        *_native_solve_arguments(config, predicted, idx, mass, dynamic, params),
        **_native_solve_keywords(config),
    )


# The passes' differentiable arguments (predicted, idx, mass, dynamic, params): x, m, params.
_PASSES_DIFFERENTIABLE = (0, 2, 4)
# The compiled passes: reverse mode by passes_vjp.cc's SolveVjpOne from what the forward call
# kept, or (Config.derivatives = "forward") forward mode by the pure-JAX passes' JVP.
_native_density_passes = autodiff.dispatch(
    reverse=autodiff.with_compiled_vjp(
        _compiled_density_passes,
        _compiled_kept_passes,
        _passes_vjp_body,
        density_passes,
        _PASSES_DIFFERENTIABLE,
    ),
    forward=autodiff.with_pure_derivatives(_compiled_density_passes, density_passes),
)


# The compiled passes with bodies: values compiled, derivatives the pure-JAX passes'.
_native_body_passes = autodiff.with_pure_derivatives(_compiled_body_passes, body_passes)


def update_velocity(position, predicted, idx, state: State, params: Params, config: Config):
    """v = (x* − x)/dt, then vorticity confinement and XSPH (each only if compiled in)."""
    velocity = _only_dynamic((predicted - position) / params.dt, state, config)
    if not (config.vorticity or config.xsph):
        return velocity
    native_xsph = config.xsph and pair_backend(config) == "native"
    dynamic = fluid_mask(state, config)
    geometry = None
    if config.vorticity or not native_xsph:
        geometry = pair_geometry(predicted, idx, config)
    change = jnp.zeros_like(velocity)
    if config.vorticity:
        acceleration = vorticity_confinement(
            geometry, velocity, state.mass, dynamic, params, config
        )
        change = change + params.dt * acceleration
    if config.xsph and native_xsph:
        change = change + _native_xsph(
            config, predicted, velocity, idx, state.mass, dynamic, params
        )
    elif config.xsph:
        change = change + xsph_viscosity(geometry, velocity, state.mass, dynamic, params, config)
    return velocity + _only_dynamic(change, state, config)


def _pure_xsph(config: Config, predicted, velocity, idx, mass, dynamic, params: Params):
    geometry = pair_geometry(predicted, idx, config)
    change = xsph_viscosity(geometry, velocity, mass, dynamic, params, config)
    return jnp.where(dynamic[:, None], change, 0.0)  # as the compiled call: none for static i


def _xsph_coefficients(params: Params, dtype):
    return jnp.stack([params.rest_density, xsph_strength(params)]).astype(dtype)


def _compiled_xsph(config: Config, predicted, velocity, idx, mass, dynamic, params: Params):
    from jpbf import native

    return native.xsph(
        predicted,
        velocity,
        idx,
        mass,
        dynamic.astype(jnp.int8),
        _xsph_coefficients(params, velocity.dtype),
        h=config.kernel_radius,
    )


def _xsph_vjp_body(
    config: Config, wanted, predicted, velocity, idx, mass, dynamic, params, _, cotangent
):
    from jpbf import native

    coefficients, unpack = jax.vjp(lambda p: _xsph_coefficients(p, velocity.dtype), params)
    x_bar, v_bar, mass_bar, coefficients_bar = native.xsph_vjp(
        predicted,
        velocity,
        idx,
        mass,
        dynamic.astype(jnp.int8),
        coefficients,
        cotangent,
        h=config.kernel_radius,
    )
    return x_bar, v_bar, mass_bar, unpack(coefficients_bar)[0]


def _compiled_xsph_kept(config: Config, *arguments):
    return _compiled_xsph(config, *arguments), ()  # its VJP needs nothing kept


# XSPH's differentiable arguments (predicted, velocity, idx, mass, dynamic, params).
_XSPH_DIFFERENTIABLE = (0, 1, 3, 5)
# The compiled XSPH: reverse mode by xsph.cc's XsphVjpOne, or forward mode by the pure-JAX
# JVP.
_native_xsph = autodiff.dispatch(
    reverse=autodiff.with_compiled_vjp(
        _compiled_xsph, _compiled_xsph_kept, _xsph_vjp_body, _pure_xsph, _XSPH_DIFFERENTIABLE
    ),
    forward=autodiff.with_pure_derivatives(_compiled_xsph, _pure_xsph),
)


def step(params: Params, state: State, neighbors, config: Config, search):
    """One PBF step (or `config.substeps` steps of dt/substeps). Returns the new state and
    the neighbour list built on the last x*."""
    if config.substeps == 1:
        return _single_step(params, state, neighbors, config, search)
    sub = params.replace(dt=params.dt / config.substeps)

    def substep(_, carry):
        return _single_step(sub, *carry, config, search)

    return jax.lax.fori_loop(0, config.substeps, substep, (state, neighbors))


# Params fields that a term switched off in the Config never reads.
_TERM_FIELDS = (
    ("scorr", ("scorr_k", "scorr_n", "scorr_dq"), "s_corr (physics.scorr_k)"),
    ("vorticity", ("vorticity",), "vorticity confinement (physics.vorticity)"),
    ("xsph", ("viscosity",), "XSPH (physics.viscosity)"),
    ("friction", ("friction",), "boundary friction (physics.friction)"),
)


def warn_compiled_out(params: Params, config: Config) -> None:
    """Warn when a derivative is taken with respect to a term's Params field that this Config
    compiled out (its derivative is exactly zero). Free at run time: the result is unused."""
    for flag, fields, term in _TERM_FIELDS:
        if not getattr(config, flag):
            for field in fields:
                if getattr(params, field) is not None:
                    autodiff.warn_if_differentiated(
                        f"the derivative with respect to Params.{field} is zero: the scene "
                        f"compiled {term} out (its value was 0); build it with a non-zero "
                        "value to differentiate it",
                        getattr(params, field),
                    )


def _single_step(params: Params, state: State, neighbors, config: Config, search):
    warn_compiled_out(params, config)
    if config.events:
        state = events.current(state, config)  # static flags and masses at this step
    with jax.named_scope("predict"):
        predicted = predict(state, params, config)
        # Moving groups where they will be: the constraint leaves static particles there.
        predicted, wall_velocity = motion.place(params, state, predicted, state.velocity, config)
    planes = reach = poses = None
    if config.bodies:
        with jax.named_scope("bodies"):
            poses = bodies.step_poses(params, state, config, predicted.dtype)  # one per group
            planes, reach = bodies.contact_planes(params, state, predicted, config, poses)
            dynamic = fluid_mask(state, config)
            predicted = collide_box(
                bodies.collide(predicted, planes, config, dynamic), config, dynamic
            )
    with jax.named_scope("neighbors"):
        neighbors = search.update(neighbors, predicted)
        idx = neighbor_indices(neighbors)
    with jax.named_scope("solve_density"):
        predicted = solve_density(predicted, idx, state, params, config, planes)
        if config.bodies:
            pushed = bodies.project_out(params, state, predicted, config, reach=reach, poses=poses)
            predicted = collide_box(pushed, config)
    with jax.named_scope("update_velocity"):
        velocity = update_velocity(state.position, predicted, idx, state, params, config)
        if config.friction:
            change = bodies.friction_change(
                params, state, predicted, velocity, planes, config, poses
            )
            velocity = velocity + _only_dynamic(change, state, config)
    if config.motion:
        moved = motion.moving(state)
        velocity = jnp.where(moved[:, None], wall_velocity, velocity)
        predicted = jnp.where((state.dynamic | moved)[:, None], predicted, state.position)
    elif config.has_static:
        # Bit-exact: static particles keep the very positions they started with.
        predicted = jnp.where(state.dynamic[:, None], predicted, state.position)
    new_state = events.advance(state, predicted, velocity)
    if config.bodies:
        leaks = bodies.leak_mask(params, state, predicted, config, reach, poses)
        leaked = jnp.sum(leaks).astype(jnp.int32)
        new_state = dataclasses.replace(new_state, leaks=state.leaks + leaked)
    return new_state, neighbors


# Rounds of `Config.iterations` passes that settle a seed (`settle`): the excess density a
# boundary's map counts beside a lattice seed (under 1 %) falls below 10⁻⁶ of ρ0.
SETTLE_ROUNDS = 16


def settle(params: Params, state: State, config: Config, rounds: int = SETTLE_ROUNDS) -> State:
    """The seed's fluid positions projected onto the density constraint against the
    walls and bodies (no gravity, no s_corr; velocities stay 0), `rounds` times
    `config.iterations` passes on one neighbour list. A seed on the lattice beside a body
    whose density map follows the continuum rather than the lattice (`density_maps`) reads
    slightly over-dense in places; unsettled, the first step would turn that push into a
    speed of push/dt."""
    from jpbf.physics import neighbors as nbr

    idx = neighbor_indices(nbr.make_search(config).allocate(state.position))
    quiet = params.replace(scorr_k=jnp.zeros_like(params.scorr_k))
    return dataclasses.replace(state, position=_settled(quiet, state, idx, config, rounds))


@functools.partial(jax.jit, static_argnames=("config", "rounds"))
def _settled(params: Params, state: State, idx, config: Config, rounds: int):
    def round_(_, x):
        s = dataclasses.replace(state, position=x)
        planes = bodies.frame_planes(params, s, config) if config.bodies else None
        return solve_density(x, idx, s, params, config, planes)

    return jax.lax.fori_loop(0, rounds, round_, state.position)


def frame_density(state: State, neighbors, config: Config, search, rest_density, wall=None):
    """SPH density at the state's own positions: self included, static neighbours too, and
    the walls' ghost lattice ρ0 φ whichever wall mode runs (with projection walls the
    constraint does not see it, but a truthful diagnostic must). `wall`:
    `walls.wall_fraction(state.position, config)` where the caller has it already."""
    neighbors = search.update(neighbors, state.position)
    idx = neighbor_indices(neighbors)
    if pair_backend(config) == "native":
        rho = _native_density(config, state.position, idx, state.mass)
    else:
        rho = _pure_density(config, state.position, idx, state.mass)
    wall = walls.wall_fraction(state.position, config) if wall is None else wall
    return rho + rest_density * wall[0], neighbors


def _pure_density(config: Config, position, idx, mass):
    return density(pair_geometry(position, idx, config), mass, config)


def _compiled_density(config: Config, position, idx, mass):
    from jpbf import native

    return native.density(position, idx, mass, h=config.kernel_radius)


_native_density = autodiff.with_pure_derivatives(_compiled_density, _pure_density)


def density_error(rho, rest_density, dynamic):
    """Mean and max over fluid particles of the compression max(ρ/ρ0 − 1, 0)."""
    compression = jnp.maximum(rho / rest_density - 1.0, 0.0)
    count = jnp.maximum(jnp.sum(dynamic), 1)
    mean = jnp.sum(jnp.where(dynamic, compression, 0.0)) / count
    return mean, jnp.max(jnp.where(dynamic, compression, 0.0))
