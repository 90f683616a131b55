"""jpbf's compiled kernels, called through `jax.ffi` on CPU: the neighbour search
(neighbors.cc), the density-constraint iterations, XSPH and a frame's density and checks
(passes.cc, passes_vjp.cc, xsph.cc, frame.cc; pairs.h).

The shared library is built at install time (setup.py). Loading it is lazy and never
raises: `available()` says whether it loaded, `unavailable_reason()` says why not.
"""

from __future__ import annotations

import ctypes
import functools
import os
import warnings
from pathlib import Path

import numpy as np

TARGET = "jpbf_neighbors"
DENSITY_TARGET = "jpbf_density_solve"
DENSITY_BODIES_TARGET = "jpbf_density_solve_bodies"
DENSITY_VJP_TARGET = "jpbf_density_solve_vjp"
DENSITY_RESIDUALS_TARGET = "jpbf_density_solve_residuals"
XSPH_TARGET = "jpbf_xsph"
XSPH_VJP_TARGET = "jpbf_xsph_vjp"
FRAME_DENSITY_TARGET = "jpbf_density"
FRAME_TARGET = "jpbf_frame"
FRAME_SEARCH_TARGET = "jpbf_frame_search"
SAMPLE_FIELD_TARGET = "jpbf_sample_field"
TRACE_FIELD_TARGET = "jpbf_trace_field"
LEAK_FIELD_TARGET = "jpbf_leak_field"
CONTACT_FIELD_TARGET = "jpbf_contact_field"
PUSH_FIELD_TARGET = "jpbf_push_field"
# The library built for every CPU, and the same sources built for CPUs with AVX2 (x86-64
# only; equal to the bit, as no sums are contracted into FMAs).
_LIBRARY_GLOBS = {"baseline": "_jpbf_native.*so", "avx2": "_jpbf_native_avx2.*so"}
# Which build to load: "auto" (AVX2 where the CPU has it and it was built), "baseline" or
# "avx2"; for comparing them.
BUILD_VARIABLE = "JPBF_NATIVE_BUILD"


def library_path(build: str = "baseline") -> Path | None:
    """The built library (`build`: "baseline" or "avx2") next to this file, if there is one."""
    found = sorted(Path(__file__).parent.glob(_LIBRARY_GLOBS[build]))
    return found[0] if found else None


def _cpu_has_avx2(baseline: Path) -> bool:
    try:
        return bool(ctypes.cdll.LoadLibrary(str(baseline)).JpbfCpuHasAvx2())
    except (OSError, AttributeError):
        return False


def _chosen_path() -> tuple[Path | None, str]:
    """(the library to load, which build it is), as `BUILD_VARIABLE` asks."""
    wanted = os.environ.get(BUILD_VARIABLE, "auto")
    if wanted not in ("auto", *_LIBRARY_GLOBS):
        raise ValueError(f"{BUILD_VARIABLE} must be auto, baseline or avx2, not {wanted!r}")
    baseline = library_path("baseline")
    if wanted == "baseline" or baseline is None:
        return baseline, "baseline"
    avx2 = library_path("avx2")
    if avx2 is not None and _cpu_has_avx2(baseline):
        return avx2, "avx2"
    if wanted == "avx2":
        raise ValueError(f"{BUILD_VARIABLE}=avx2, but it was not built or this CPU lacks AVX2")
    return baseline, "baseline"


def build() -> str | None:
    """Which build of the library runs ("baseline" or "avx2"); None where none loaded."""
    return _load_build()[1]


def _load() -> str | None:
    """Load and register the FFI targets once; the reason it failed, or None."""
    return _load_build()[0]


@functools.lru_cache(maxsize=1)
def _load_build() -> tuple[str | None, str | None]:
    """(None, the build loaded), or (the reason nothing loaded, None)."""
    try:
        path, chosen = _chosen_path()
    except ValueError as error:  # the backends fall back to pure JAX: say so once
        warnings.warn(f"{error}; jpbf's compiled kernels are off", stacklevel=2)
        return str(error), None
    if path is None:
        return (
            "jpbf's compiled kernels were not built (no C++ compiler or jaxlib "
            "headers at install time?); reinstall with `pip install -e .`"
        ), None
    try:
        import jax

        library = ctypes.cdll.LoadLibrary(str(path))
        jax.ffi.register_ffi_target(
            TARGET, jax.ffi.pycapsule(library.JpbfNeighbors), platform="cpu"
        )
        jax.ffi.register_ffi_target(
            DENSITY_TARGET, jax.ffi.pycapsule(library.JpbfDensitySolve), platform="cpu"
        )
        jax.ffi.register_ffi_target(
            DENSITY_BODIES_TARGET,
            jax.ffi.pycapsule(library.JpbfDensitySolveBodies),
            platform="cpu",
        )
        jax.ffi.register_ffi_target(
            DENSITY_VJP_TARGET, jax.ffi.pycapsule(library.JpbfDensitySolveVjp), platform="cpu"
        )
        jax.ffi.register_ffi_target(
            DENSITY_RESIDUALS_TARGET,
            jax.ffi.pycapsule(library.JpbfDensitySolveResiduals),
            platform="cpu",
        )
        jax.ffi.register_ffi_target(
            XSPH_TARGET, jax.ffi.pycapsule(library.JpbfXsph), platform="cpu"
        )
        jax.ffi.register_ffi_target(
            XSPH_VJP_TARGET, jax.ffi.pycapsule(library.JpbfXsphVjp), platform="cpu"
        )
        jax.ffi.register_ffi_target(
            FRAME_DENSITY_TARGET, jax.ffi.pycapsule(library.JpbfDensity), platform="cpu"
        )
        jax.ffi.register_ffi_target(
            FRAME_TARGET, jax.ffi.pycapsule(library.JpbfFrame), platform="cpu"
        )
        jax.ffi.register_ffi_target(
            FRAME_SEARCH_TARGET, jax.ffi.pycapsule(library.JpbfFrameSearch), platform="cpu"
        )
        jax.ffi.register_ffi_target(
            LEAK_FIELD_TARGET, jax.ffi.pycapsule(library.JpbfLeakField), platform="cpu"
        )
        jax.ffi.register_ffi_target(
            CONTACT_FIELD_TARGET, jax.ffi.pycapsule(library.JpbfContactField), platform="cpu"
        )
        jax.ffi.register_ffi_target(
            PUSH_FIELD_TARGET, jax.ffi.pycapsule(library.JpbfPushField), platform="cpu"
        )
        jax.ffi.register_ffi_target(
            SAMPLE_FIELD_TARGET, jax.ffi.pycapsule(library.JpbfSampleField), platform="cpu"
        )
        jax.ffi.register_ffi_target(
            TRACE_FIELD_TARGET, jax.ffi.pycapsule(library.JpbfTraceField), platform="cpu"
        )
    except (OSError, AttributeError, RuntimeError, ValueError) as error:
        return f"jpbf's compiled kernels at {path} could not be loaded: {error}", None
    return None, chosen


def _require():
    """Raise the reason the library is unavailable, if it is."""
    reason = _load()
    if reason is not None:
        raise RuntimeError(reason)


def resolve(name: str, choices, fallback: str, what: str, platform: str | None = None) -> str:
    """The backend `name` (one of `choices`) stands for on `platform` (default: JAX's).

    "auto" is `native` on CPU where the library was built (measured faster in
    experiments/bench_step.py), else `fallback`; an explicit `native` that cannot run, or an
    unknown name, raises one line naming `what` ("neighbour", "pair").
    """
    import jax

    platform = platform or jax.default_backend()
    if name == "auto":
        return "native" if platform == "cpu" and available() else fallback
    if name == "native":
        if platform != "cpu":
            raise ValueError(
                f"the native {what} backend runs on CPU only, not {platform}; use {fallback}"
            )
        if not available():
            raise RuntimeError(unavailable_reason())
    elif name not in choices:
        raise ValueError(f"unknown {what} backend {name!r} ({', '.join(choices)})")
    return name


def available() -> bool:
    return _load() is None


def unavailable_reason() -> str | None:
    return _load()


def search(position, capacity: int, lo, cell_size, counts, h2: float):
    """Neighbour indices [..., N, capacity] (padded with N) and the largest count [...].

    Any leading dimensions are a batch: `vmap` stacks members there ("broadcast_all") and
    the library loops over them in one call.
    """
    import jax
    import jax.numpy as jnp

    _require()
    batch_shape, n = position.shape[:-2], position.shape[-2]
    call = jax.ffi.ffi_call(
        TARGET,
        (
            jax.ShapeDtypeStruct(batch_shape + (n, capacity), jnp.int32),
            jax.ShapeDtypeStruct(batch_shape, jnp.int32),
        ),
        vmap_method="broadcast_all",
    )
    return call(
        position,
        lo=np.asarray(lo, np.float64),
        cell_size=np.asarray(cell_size, np.float64),
        counts=np.asarray(counts, np.int64),
        h2=np.float64(h2),
    )


# Ghost rows per wall the compiled passes hold (pairs.h's kMaxRows / 2).
MAX_WALL_ROWS = 16


def _wall_attributes(walls: dict | None) -> dict:
    """A wall table (`margin`, `scale`, `offsets`, `planes`; None: no walls) as FFI attributes."""
    if walls is None:
        return dict(
            walls=False,
            wall_margin=np.float64(0.0),
            wall_scale=np.float64(0.0),
            wall_offsets=np.zeros(1),
            wall_q2=np.zeros(1),
            wall_multiplicity=np.zeros(1),
            wall_terms=np.zeros(1, np.int64),
        )
    if len(walls["offsets"]) > MAX_WALL_ROWS:
        raise ValueError(
            f"the native passes hold at most {MAX_WALL_ROWS} ghost rows per wall "
            f"(kernel radius over {MAX_WALL_ROWS} spacings); use pair_backend jax"
        )
    planes = walls["planes"]
    return dict(
        walls=True,
        wall_margin=np.float64(walls["margin"]),
        wall_scale=np.float64(walls["scale"]),
        wall_offsets=np.asarray(walls["offsets"], np.float64),
        wall_q2=np.asarray([q2 for plane in planes for q2, _ in plane], np.float64),
        wall_multiplicity=np.asarray([m for plane in planes for _, m in plane], np.float64),
        wall_terms=np.asarray([len(plane) for plane in planes], np.int64),
    )


def _solve_attributes(iterations, h, lo, hi, unilateral, scorr, walls) -> dict:
    return dict(
        iterations=np.int64(iterations),
        h=np.float64(h),
        lo=np.asarray(lo, np.float64),
        hi=np.asarray(hi, np.float64),
        unilateral=bool(unilateral),
        scorr=bool(scorr),
        **_wall_attributes(walls),
    )


def density_solve(
    position,
    idx,
    mass,
    dynamic,
    params,
    *,
    iterations: int,
    h: float,
    lo,
    hi,
    unilateral: bool,
    scorr: bool,
    walls: dict | None = None,
):
    """`iterations` PBF density passes on `position` [..., N, dim] (see passes.cc).

    `params` is [..., 5]: (ρ0, ε, s_corr k, s_corr n, s_corr Δq/h) in the positions' dtype;
    `dynamic` is int8. `walls` (None: projection walls) holds a `walls.WallTable`'s
    `margin`, `scale`, `offsets` and `planes`. Leading dimensions are a batch, as in
    `search`. No derivative rule: solver.py gives it one.
    """
    import jax

    _require()
    call = jax.ffi.ffi_call(
        DENSITY_TARGET,
        jax.ShapeDtypeStruct(position.shape, position.dtype),
        vmap_method="broadcast_all",
    )
    return call(
        position,
        idx,
        mass,
        dynamic,
        params,
        **_solve_attributes(iterations, h, lo, hi, unilateral, scorr, walls),
    )


def density_solve_bodies(
    position,
    idx,
    mass,
    dynamic,
    params,
    planes,
    *,
    iterations: int,
    h: float,
    lo,
    hi,
    unilateral: bool,
    scorr: bool,
    walls: dict,
    wall_density: bool,
    body_margin: float,
    plane_roles,
):
    """`density_solve` with each particle's boundary planes `planes` [..., N, P, dim + 1]
    (normal, offset: `bodies.Planes`) and what each does, `plane_roles` (P bits,
    `bodies.COLLIDE`, `bodies.DENSITY`): a plane's rest lattice enters the constraint,
    fluid is kept `body_margin` on its side. `walls` is the wall table (always: the planes
    use its one-wall terms); `wall_density` says whether the domain's walls count."""
    import jax

    _require()
    call = jax.ffi.ffi_call(
        DENSITY_BODIES_TARGET,
        jax.ShapeDtypeStruct(position.shape, position.dtype),
        vmap_method="broadcast_all",
    )
    attributes = _solve_attributes(iterations, h, lo, hi, unilateral, scorr, walls)
    attributes["walls"] = bool(wall_density)
    return call(
        position,
        idx,
        mass,
        dynamic,
        params,
        planes,
        **attributes,
        body_margin=np.float64(body_margin),
        plane_roles=np.asarray(plane_roles, np.int64),
    )


# Per particle and pass, what the forward call keeps for the VJP beside the positions:
# λ, C, the denominator, the unilateral max's slope, ρ, Σ_j |∇_j C_i|² (pairs.h's kValues),
# then ∇_i C_i and ∇φ_i.
KEPT_VALUES = 6


def density_solve_residuals(position, idx, mass, dynamic, params, **keywords):
    """`density_solve` (the same arguments), also returning what its VJP needs: (positions
    after the passes, (iterates, unclipped positions, per-particle values)), the last three
    [..., passes, N, ·]."""
    import jax

    _require()
    passes, n, dim = keywords["iterations"], position.shape[-2], position.shape[-1]
    batch = position.shape[:-2]

    def shape(*tail):
        return jax.ShapeDtypeStruct((*batch, passes, n, *tail), position.dtype)

    call = jax.ffi.ffi_call(
        DENSITY_RESIDUALS_TARGET,
        (
            jax.ShapeDtypeStruct(position.shape, position.dtype),
            shape(dim),
            shape(dim),
            shape(KEPT_VALUES + 2 * dim),
        ),
        vmap_method="broadcast_all",
    )
    out, *kept = call(position, idx, mass, dynamic, params, **_solve_attributes(**keywords))
    return out, tuple(kept)


def density_solve_vjp(
    idx,
    mass,
    dynamic,
    params,
    cotangent,
    kept,
    *,
    mass_cotangent: bool = True,
    params_cotangent: bool = True,
    **keywords,
):
    """The VJP of `density_solve` (the same keywords) from what `density_solve_residuals`
    kept: given the cotangent of its output positions, (cotangent of position, of mass, of
    params), computed in compiled code (passes_vjp.cc's SolveVjpOne). Without `mass_cotangent`
    or `params_cotangent` that cotangent is not computed (zeros come back), which saves
    their pair terms; the positions' is the same to the bit."""
    import jax

    _require()
    call = jax.ffi.ffi_call(
        DENSITY_VJP_TARGET,
        (
            jax.ShapeDtypeStruct(cotangent.shape, cotangent.dtype),
            jax.ShapeDtypeStruct(mass.shape, mass.dtype),
            jax.ShapeDtypeStruct(params.shape, params.dtype),
        ),
        vmap_method="broadcast_all",
    )
    return call(
        idx,
        mass,
        dynamic,
        params,
        cotangent,
        *kept,
        mass_cotangent=bool(mass_cotangent),
        params_cotangent=bool(params_cotangent),
        **_solve_attributes(**keywords),
    )


def xsph(position, velocity, idx, mass, dynamic, params, *, h: float):
    """XSPH velocity change c Σ_j V_j W_ij (v_j − v_i) [..., N, dim] (see xsph.cc);
    `params` is [..., 2] = (ρ0, c). No derivative rule: solver.py gives it one."""
    import jax

    _require()
    call = jax.ffi.ffi_call(
        XSPH_TARGET,
        jax.ShapeDtypeStruct(velocity.shape, velocity.dtype),
        vmap_method="broadcast_all",
    )
    return call(position, velocity, idx, mass, dynamic, params, h=np.float64(h))


def xsph_vjp(position, velocity, idx, mass, dynamic, params, cotangent, *, h: float):
    """The VJP of `xsph`: given the cotangent of its output, (cotangent of position, of
    velocity, of mass, of params), computed in compiled code (xsph.cc's XsphVjpOne)."""
    import jax

    _require()
    like = (position, velocity, mass, params)
    call = jax.ffi.ffi_call(
        XSPH_VJP_TARGET,
        tuple(jax.ShapeDtypeStruct(a.shape, a.dtype) for a in like),
        vmap_method="broadcast_all",
    )
    return call(position, velocity, idx, mass, dynamic, params, cotangent, h=np.float64(h))


def density(position, idx, mass, *, h: float):
    """SPH density m_i W(0) + Σ_j m_j W_ij [..., N] (see frame.cc). No derivative rule:
    solver.py gives it one."""
    import jax

    _require()
    call = jax.ffi.ffi_call(
        FRAME_DENSITY_TARGET,
        jax.ShapeDtypeStruct(mass.shape, mass.dtype),
        vmap_method="broadcast_all",
    )
    return call(position, idx, mass, h=np.float64(h))


def _active_flags(active, points):
    """`active` [...] bool as the field calls take it: uint8, or empty (every point)."""
    import jax.numpy as jnp

    if active is None:
        return np.zeros((0,), np.uint8)
    return jnp.broadcast_to(active, points.shape[:-1]).astype(jnp.uint8)


def sample_field(values, unsigned_cells, x, *, origin, cell: float, active=None):
    """A sampled distance field's s [...] and renormalised gradient [..., dim] at points
    [..., dim] (fields.cc; `jpbf.physics.bodies.sample_field` is the reference). `values` and
    `unsigned_cells` (uint8 per cell, or an empty array) are the field's, never batched.
    `active` [...] bool (None: all): the points read; the others get s = 0 and ∇s = 0."""
    import jax

    _require()
    call = jax.ffi.ffi_call(
        SAMPLE_FIELD_TARGET,
        (jax.ShapeDtypeStruct(x.shape[:-1], x.dtype), jax.ShapeDtypeStruct(x.shape, x.dtype)),
        vmap_method="expand_dims",
    )
    return call(
        values,
        unsigned_cells,
        x,
        _active_flags(active, x),
        origin=np.asarray(origin, np.float64),
        cell=np.float64(cell),
    )


def _move_attributes(origin, cell, steps, role) -> dict:
    """The attributes the field calls along moves share: the grid, the trace's advances, and
    `role` = (absolute, middle, half_thickness), how D comes from s."""
    absolute, middle, half_thickness = role
    return dict(
        origin=np.asarray(origin, np.float64),
        cell=np.float64(cell),
        steps=np.int64(steps),
        absolute=np.int64(absolute),
        middle=np.float64(middle),
        half_thickness=np.float64(half_thickness),
    )


def leak_field(
    values,
    unsigned_cells,
    before,
    after,
    *,
    origin,
    cell,
    tolerance,
    steps,
    role,
    active=None,
    reach=None,
):
    """The leak count's test of one body along moves before → after [..., dim] (fields.cc;
    `jpbf.physics.bodies.leak_mask`'s reference path): uint8 [...], 1 where the move ends
    inside the body or passes through it. `role` as `trace_field`'s. `active` [...] bool
    (None: all): the moves tested; the others read 0. `reach` (None, or (point [..., dim],
    d [...], lipschitz, slack)): where each move's trace last read the field, which bounds D
    from below (`jpbf.physics.bodies.Reach.floor`); the moves whose bounds at both ends leave
    no room to reach the surface read 0 untested."""
    import jax

    _require()
    call = jax.ffi.ffi_call(
        LEAK_FIELD_TARGET,
        jax.ShapeDtypeStruct(before.shape[:-1], np.uint8),
        vmap_method="expand_dims",
    )
    point, d, bound = _reach_arguments(reach, before.dtype)
    return call(
        values,
        unsigned_cells,
        before,
        after,
        _active_flags(active, before),
        point,
        d,
        tolerance=np.float64(tolerance),
        **bound,
        **_move_attributes(origin, cell, steps, role),
    )


def _reach_arguments(reach, dtype):
    """`reach` (None, or (point, d, lipschitz, slack)) as the field calls take it: the two
    arrays (empty: none; not differentiated) and the bound's attributes."""
    import jax

    if reach is None:
        empty = np.zeros((0,), dtype)
        return empty, empty, dict(lipschitz=np.float64(0.0), slack=np.float64(0.0))
    point, d, lipschitz, slack = reach
    bound = dict(lipschitz=np.float64(lipschitz), slack=np.float64(slack))
    return jax.lax.stop_gradient(point), jax.lax.stop_gradient(d), bound


def push_field(
    values, unsigned_cells, x, *, origin, cell, margin, rounds, role, dynamic=None, reach=None
):
    """The push out of a body that never moves (fields.cc; `jpbf.physics.bodies.project_out`
    is the reference): points x [..., dim], `rounds` times moved along ∇D to D = `margin`
    where D is less. `dynamic` [...] bool (None: all): the points that move. `reach` as
    `leak_field`'s: the first round reads only where its bound leaves a push possible."""
    import jax

    _require()
    call = jax.ffi.ffi_call(
        PUSH_FIELD_TARGET, jax.ShapeDtypeStruct(x.shape, x.dtype), vmap_method="expand_dims"
    )
    point, d, bound = _reach_arguments(reach, x.dtype)
    attributes = _move_attributes(origin, cell, rounds, role)
    attributes["rounds"] = attributes.pop("steps")
    return call(
        values,
        unsigned_cells,
        x,
        _active_flags(dynamic, x),
        point,
        d,
        margin=np.float64(margin),
        **bound,
        **attributes,
    )


def contact_field(
    values,
    unsigned_cells,
    density_values,
    density_cells,
    start,
    end,
    *,
    origin,
    cell,
    margin,
    steps,
    role,
):
    """`trace_field`'s trace and a density map's read at `end` in one call (fields.cc): (point,
    D, ∇D, δ, ∇δ). The map (`density_values`, `density_cells`) must lie on the distance's
    grid (`origin`, `cell`, its shape)."""
    fields = (values, unsigned_cells, density_values, density_cells)
    attributes = _move_attributes(origin, cell, steps, role)
    return _traced(CONTACT_FIELD_TARGET, fields, start, end, margin, attributes, mapped=True)


def trace_field(values, unsigned_cells, start, end, *, origin, cell, margin, steps, role):
    """Sphere tracing of a sampled field's body along moves start → end [..., dim]
    (fields.cc; `jpbf.physics.bodies.trace` is the reference): (point, D, ∇D). `role`: (absolute,
    middle, half_thickness), how D comes from s."""
    attributes = _move_attributes(origin, cell, steps, role)
    return _traced(TRACE_FIELD_TARGET, (values, unsigned_cells), start, end, margin, attributes)


def _traced(target, fields, start, end, margin, attributes, mapped=False):
    """A trace call: (point, D, ∇D), and (δ, ∇δ) of a density map where `mapped`."""
    import jax

    _require()
    like_points = jax.ShapeDtypeStruct(start.shape, start.dtype)
    like_values = jax.ShapeDtypeStruct(start.shape[:-1], start.dtype)
    outputs = (like_points, like_values, like_points) + (
        (like_values, like_points) if mapped else ()
    )
    call = jax.ffi.ffi_call(target, outputs, vmap_method="expand_dims")
    return call(*fields, start, end, margin=np.float64(margin), **attributes)


def _frame_call(target, mass):
    """The FFI call of a frame pass: ρ without the walls, φ, the number density, bulk."""
    import jax

    like_mass = jax.ShapeDtypeStruct(mass.shape, mass.dtype)
    return jax.ffi.ffi_call(
        target,
        (like_mass, like_mass, like_mass, jax.ShapeDtypeStruct(mass.shape, np.int8)),
        vmap_method="broadcast_all",
    )


def _frame_attributes(h, lo, hi, walls, moment_scale, surface_offset) -> dict:
    attributes = _wall_attributes(walls)
    del attributes["walls"], attributes["wall_margin"]
    return dict(
        h=np.float64(h),
        lo=np.asarray(lo, np.float64),
        hi=np.asarray(hi, np.float64),
        moment_scale=np.float64(moment_scale),
        surface_offset=np.float64(surface_offset),
        **attributes,
    )


def frame(
    position,
    idx,
    mass,
    dynamic,
    planes=None,
    *,
    h: float,
    lo,
    hi,
    walls: dict,
    moment_scale,
    surface_offset,
    plane_roles=(),
):
    """A frame's sums in one pass (see frame.cc's FrameOne): ρ without the walls [..., N], the
    walls' and bodies' φ [..., N], the kernel number density [..., N] and the bulk flag
    [..., N] (int8). `walls` is a wall table as `density_solve` takes it (whichever wall mode
    runs: a diagnostic counts the ghost lattice); `dynamic` is int8; `planes`, None or the
    bodies' packed planes [..., N, P, dim + 1] with `plane_roles` (P bits): those with the
    density bit count their lattice as the density passes do. No derivative rule: a
    diagnostic."""
    _require()
    planes, roles = _frame_planes(planes, plane_roles, position.dtype)
    return _frame_call(FRAME_TARGET, mass)(
        position,
        idx,
        mass,
        dynamic,
        planes,
        plane_roles=roles,
        **_frame_attributes(h, lo, hi, walls, moment_scale, surface_offset),
    )


def _frame_planes(planes, plane_roles, dtype):
    """A frame pass's planes operand and roles attribute (an empty array and none without
    bodies)."""
    if planes is None:
        return np.zeros((0,), np.dtype(dtype)), np.zeros((0,), np.int64)
    return planes, np.asarray(plane_roles, np.int64)


def frame_search(
    position,
    mass,
    dynamic,
    planes=None,
    *,
    h: float,
    lo,
    hi,
    walls: dict,
    moment_scale,
    surface_offset,
    cell_lo,
    cell_size,
    counts,
    h2: float,
    plane_roles=(),
):
    """`frame`'s sums on neighbours it finds itself, with `search`'s grid (`cell_lo`,
    `cell_size`, `counts`, `h2`) and in its order: `frame` on `search`'s lists to the bit,
    with no capacity to run out of (see frame.cc's FrameSearchOne)."""
    _require()
    planes, roles = _frame_planes(planes, plane_roles, position.dtype)
    return _frame_call(FRAME_SEARCH_TARGET, mass)(
        position,
        mass,
        dynamic,
        planes,
        plane_roles=roles,
        h2=np.float64(h2),
        cell_lo=np.asarray(cell_lo, np.float64),
        cell_size=np.asarray(cell_size, np.float64),
        cell_counts=np.asarray(counts, np.int64),
        **_frame_attributes(h, lo, hi, walls, moment_scale, surface_offset),
    )
