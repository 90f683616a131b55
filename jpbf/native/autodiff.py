"""Every custom transformation rule of the package, on JAX's public API only
(`jax.custom_jvp`, `jax.custom_vjp`, `jax.custom_batching.custom_vmap`): the derivatives of
the compiled (FFI) calls, a gradient clip, a warning on a derivative that is zero by
construction, and a batching rule for a branch's condition.

The compiled calls:

An FFI call has no derivative of its own. Each compiled call implements a pure-JAX function
(the reference), and takes its derivatives in one of two ways:

- `with_pure_derivatives`: a `jax.custom_jvp` whose tangent is the pure-JAX function's JVP
  at the same inputs. Forward mode (`jvp`, `jacfwd`) runs that JVP; `grad` transposes it
  (the pure-JAX VJP, no compiled code on the way back). Used where no compiled VJP exists
  and for `Config.derivatives = "forward"`.
- `with_compiled_vjp`: a `jax.custom_vjp` whose backward pass is a compiled VJP fed by what
  the forward call kept. Reverse mode only (JAX's public API has no way to give one function
  both a compiled transpose and a forward mode); `jax.jvp` through it raises JAX's
  "can't apply forward-mode autodiff (jvp) to a custom_vjp function". A forward pass that
  is not differentiated, and the forward sweep of a checkpointed gradient, call the plain
  compiled function, which keeps nothing.

The compiled VJP itself is differentiable (`with_pure_vjp_derivative`): its derivative is
the pure-JAX VJP's, so gradients of gradients work in reverse mode.

`dispatch` picks one of the two per `Config.derivatives`, a static choice: a program is
traced for one of them.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.custom_batching
import jax.numpy as jnp

DERIVATIVES = ("reverse", "forward")


def with_pure_derivatives(compiled, pure, static: int = 1):
    """`compiled(*fixed, *arrays)` for values, with the derivatives of `pure(*fixed,
    *arrays)`: forward mode by its JVP, reverse mode by that JVP transposed. The first
    `static` arguments (a Config, a body) are hashable and not differentiated. `vmap` and
    checkpointing pass through."""
    function = jax.custom_jvp(compiled, nondiff_argnums=tuple(range(static)))

    @function.defjvp
    def jvp(*arguments):
        *fixed, primals, tangents = arguments
        _, tangent = jax.jvp(functools.partial(pure, *fixed), primals, tangents)
        return function(*fixed, *primals), tangent

    return function


def _pure_vjp(pure, differentiable, config, arguments, cotangent):
    """`pure(config, *arguments)`'s VJP: the cotangents of the arguments at `differentiable`."""

    def restricted(*chosen):
        full = list(arguments)
        for k, value in zip(differentiable, chosen):
            full[k] = value
        return pure(config, *full)

    return jax.vjp(restricted, *(arguments[k] for k in differentiable))[1](cotangent)


def with_pure_vjp_derivative(compiled_vjp, pure, differentiable):
    """`compiled_vjp(config, wanted, *arguments, kept, cotangent)`, the compiled VJP of
    `pure` (cotangents of the arguments at `differentiable`; `wanted`, one bool each, says
    which a caller uses, and the others may come back as zeros), differentiated in turn as
    the pure-JAX function's VJP, which computes them all."""
    function = jax.custom_jvp(compiled_vjp, nondiff_argnums=(0, 1))

    @function.defjvp
    def jvp(config, wanted, primals, tangents):
        *arguments, _, cotangent = primals
        *t_arguments, _, t_cotangent = tangents

        def pure_vjp(*arguments_and_cotangent):
            *arguments, cotangent = arguments_and_cotangent
            return _pure_vjp(pure, differentiable, config, arguments, cotangent)

        _, tangent = jax.jvp(pure_vjp, (*arguments, cotangent), (*t_arguments, t_cotangent))
        return function(config, wanted, *primals), tangent

    return function


def _is_primal(x):
    return isinstance(x, jax.custom_derivatives.CustomVJPPrimal)


def _values(argument):
    return jax.tree_util.tree_map(lambda p: p.value, argument, is_leaf=_is_primal)


def _perturbed(argument) -> bool:
    leaves = jax.tree_util.tree_leaves(argument, is_leaf=_is_primal)
    return any(p.perturbed for p in leaves)


def _kept_with_pure_derivatives(compiled_kept, pure):
    """`compiled_kept` differentiable in its value (the pure-JAX JVP), its kept arrays
    constants: a gradient of a gradient differentiates the forward call, and the compiled
    VJP's own derivative (`with_pure_vjp_derivative`) never reads the kept arrays'."""
    function = jax.custom_jvp(compiled_kept, nondiff_argnums=(0,))

    @function.defjvp
    def jvp(config, primals, tangents):
        out, kept = function(config, *primals)
        _, tangent = jax.jvp(functools.partial(pure, config), primals, tangents)
        return (out, kept), (tangent, jax.tree_util.tree_map(jnp.zeros_like, kept))

    return function


def with_compiled_vjp(compiled, compiled_kept, compiled_vjp, pure, differentiable):
    """`compiled(config, *arguments)` with reverse mode by a compiled VJP.

    `compiled_kept(config, *arguments)` returns (the same value, what the VJP needs, a tuple
    of arrays); `compiled_vjp(config, wanted, *arguments, kept, cotangent)` returns the
    cotangents of the arguments at `differentiable` (positions in `arguments`; a pytree
    such as Params counts as one), computing only those `wanted` says are perturbed (the
    others may be zeros). The other arguments (integer indices, masks) get none."""
    vjp = with_pure_vjp_derivative(compiled_vjp, pure, differentiable)
    kept_call = _kept_with_pure_derivatives(compiled_kept, pure)
    function = jax.custom_vjp(compiled, nondiff_argnums=(0,))

    def forward(config, *arguments):
        values = tuple(_values(a) for a in arguments)
        wanted = tuple(_perturbed(arguments[k]) for k in differentiable)
        out, kept = kept_call(config, *values)
        # `wanted` travels as the residuals' structure (None or ()), which stays static.
        return out, (tuple(() if w else None for w in wanted), values, kept)

    def backward(config, residuals, cotangent):
        flags, values, kept = residuals
        if isinstance(cotangent, jax.custom_derivatives.SymbolicZero):
            return (None,) * len(values)
        wanted = tuple(flag is not None for flag in flags)
        bars = vjp(config, wanted, *values, kept, cotangent)
        out = [None] * len(values)
        for k, w, bar in zip(differentiable, wanted, bars):
            out[k] = bar if w else None
        return tuple(out)

    function.defvjp(forward, backward, symbolic_zeros=True)
    return function


def dispatch(reverse, forward):
    """`f(config, *arguments)`: `reverse` or `forward` as `config.derivatives` says."""

    def function(config, *arguments):
        chosen = forward if config.derivatives == "forward" else reverse
        return chosen(config, *arguments)

    return function


# ----------------------------------------------------------------------------- other rules


@jax.custom_vjp
def clip_gradient(tree, max_norm):
    """The identity, whose reverse-mode gradient is scaled down to a global norm ≤ `max_norm`.

    Over long horizons the gradient through many steps grows (docs/gradients.md: |dL/dc| ×4000
    from 10 to 50 steps); clipping it at every step bounds that growth, at the price of no longer
    being the exact gradient. Integer and bool leaves pass untouched; `max_norm` gets no gradient.
    """
    return tree


def _clip_forward(tree, max_norm):
    return tree, max_norm


def _clip_backward(max_norm, g):
    floats = [x for x in jax.tree_util.tree_leaves(g) if jnp.issubdtype(x.dtype, jnp.inexact)]
    norm = jnp.sqrt(sum(jnp.sum(x * x) for x in floats))
    scale = jnp.minimum(1.0, max_norm / jnp.maximum(norm, jnp.finfo(max_norm.dtype).tiny))
    scaled = jax.tree_util.tree_map(
        lambda x: x * scale if jnp.issubdtype(x.dtype, jnp.inexact) else x, g
    )
    return scaled, jnp.zeros_like(max_norm)


clip_gradient.defvjp(_clip_forward, _clip_backward)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def warn_if_differentiated(message: str, value):
    """The identity on `value`, warning `message` when a derivative with respect to it is
    traced (a derivative the caller knows to be zero: a term compiled out)."""
    return value


def _warn_if_differentiated_jvp(message, primals, tangents):
    # Called only while tracing a derivative; a symbolic zero means `value` is not what is
    # being differentiated.
    if not isinstance(tangents[0], jax.custom_derivatives.SymbolicZero):
        warnings.warn(message, stacklevel=2)
    return primals[0], tangents[0]


warn_if_differentiated.defjvp(_warn_if_differentiated_jvp, symbolic_zeros=True)


@jax.custom_batching.custom_vmap
def any_in_batch(mask):
    """jnp.any(mask); under vmap, any over the whole batch (unbatched), so that a cond on
    it stays one cond rather than a select that runs both branches for every member."""
    return jnp.any(mask)


@any_in_batch.def_vmap
def _any_in_batch_vmap(axis_size, in_batched, mask):
    return jnp.any(mask), False
