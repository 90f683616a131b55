"""The compiled neighbour search (neighbors.cc), called through `jax.ffi` on CPU.

The shared library is built at install time (setup.py). Loading it is lazy and never
raises: `available()` says whether it loaded, `unavailable_reason()` says why not.
"""

from __future__ import annotations

import ctypes
import functools
from pathlib import Path

import numpy as np

TARGET = "jpbf_neighbors"
_LIBRARY_GLOB = "_jpbf_neighbors*.so"


def library_path() -> Path | None:
    """The built library next to this file, if there is one."""
    found = sorted(Path(__file__).parent.glob(_LIBRARY_GLOB))
    return found[0] if found else None


@functools.lru_cache(maxsize=1)
def _load() -> str | None:
    """Load and register the FFI target once; the reason it failed, or None."""
    path = library_path()
    if path is None:
        return ("jpbf's compiled neighbour search was not built (no C++ compiler or jaxlib "
                "headers at install time?); reinstall with `pip install -e .`")
    try:
        import jax

        library = ctypes.cdll.LoadLibrary(str(path))
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(library.JpbfNeighbors), platform="cpu")
    except (OSError, AttributeError, RuntimeError, ValueError) as error:
        return f"jpbf's compiled neighbour search at {path} could not be loaded: {error}"
    return None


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

    reason = _load()
    if reason is not None:
        raise RuntimeError(reason)
    batch_shape, n = position.shape[:-2], position.shape[-2]
    call = jax.ffi.ffi_call(
        TARGET,
        (jax.ShapeDtypeStruct(batch_shape + (n, capacity), jnp.int32),
         jax.ShapeDtypeStruct(batch_shape, jnp.int32)),
        vmap_method="broadcast_all",
    )
    return call(
        position,
        lo=np.asarray(lo, np.float64),
        cell_size=np.asarray(cell_size, np.float64),
        counts=np.asarray(counts, np.int64),
        h2=np.float64(h2),
    )
