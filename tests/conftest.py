"""Shared fixtures. float64 is switched on for the session so references can be exact. A
float32 test runs with it off, as a user's run does (`float32_without_x64`): one marked
`float32`, or parametrized with "float32" (the CLI tests run in a fresh process with JAX's
default precision anyway)."""

import os

# The compiled kernels' tests of work split between threads need two threads, whatever the
# runner's cores or an inherited setting (a one-core runner would run them on one). Set
# before jpbf loads them.
os.environ["JPBF_NATIVE_THREADS"] = "2"

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import jpbf  # noqa: E402


def _is_float32(value) -> bool:
    if isinstance(value, str):
        return value == "float32"
    return value is np.float32 or (isinstance(value, np.dtype) and value == np.float32)


def _runs_in_float32(item) -> bool:
    if item.get_closest_marker("float64"):
        return False
    if item.get_closest_marker("float32"):
        return True
    params = getattr(getattr(item, "callspec", None), "params", {})
    return any(_is_float32(value) for value in params.values())


@pytest.fixture(autouse=True)
def float32_without_x64(request):
    """float32 tests without jax_enable_x64, so that a Python float or a NumPy float64 that
    promotes a float32 array shows as it would in a user's process."""
    if not _runs_in_float32(request.node):
        yield
        return
    with jax.enable_x64(False):
        yield


def tank_scene(dim=2, spacing=0.02, depth=0.2, width=0.2, layers=3, **solver):
    """Water at rest in a tank of static particles (floor and side walls)."""
    t = layers * spacing
    if dim == 2:
        domain = [width + 2 * t, depth + 0.1 + t]
        static = [
            {"name": "floor", "min": [0.0, 0.0], "max": [domain[0], t]},
            {"name": "left", "min": [0.0, t], "max": [t, domain[1]]},
            {"name": "right", "min": [width + t, t], "max": [domain[0], domain[1]]},
        ]
        fluid = [{"name": "water", "min": [t, t], "max": [t + width, t + depth]}]
    else:
        domain = [width + 2 * t, depth + 0.06 + t, width + 2 * t]
        static = [
            {"min": [0.0, 0.0, 0.0], "max": [domain[0], t, domain[2]]},
            {"min": [0.0, t, 0.0], "max": [t, domain[1], domain[2]]},
            {"min": [width + t, t, 0.0], "max": [domain[0], domain[1], domain[2]]},
            {"min": [t, t, 0.0], "max": [width + t, domain[1], t]},
            {"min": [t, t, width + t], "max": [width + t, domain[1], domain[2]]},
        ]
        fluid = [{"min": [t, t, t], "max": [t + width, t + depth, t + width]}]
    for box in static:
        box["boundary"] = "particles"
    return {
        "dim": dim,
        "steps": 100,
        "domain": {"min": [0.0] * dim, "max": domain},
        "particles": {"spacing": spacing},
        "fluid": fluid,
        "static": static,
        "solver": {"dt": 0.004, "iterations": 4, **solver},
        "output": {"save_every": 25},
    }


def box_scene(dim=2, spacing=0.02, **sections):
    """A free block of fluid in a box (no static particles)."""
    extent = [0.6, 0.4] if dim == 2 else [0.3, 0.3, 0.2]
    block = [0.2, 0.2] if dim == 2 else [0.1, 0.12, 0.1]
    scene = {
        "dim": dim,
        "steps": 40,
        "domain": {"min": [0.0] * dim, "max": extent},
        "particles": {"spacing": spacing},
        "fluid": [{"min": [0.0] * dim, "max": block}],
        "solver": {"dt": 0.004, "iterations": 4},
        "output": {"save_every": 10},
    }
    for key, value in sections.items():
        scene.setdefault(key, {}).update(value) if isinstance(value, dict) else scene.__setitem__(
            key, value
        )
    return scene


@pytest.fixture(scope="session")
def tank2d():
    scene = jpbf.validate(tank_scene(2))
    return scene, jpbf.build(scene, dtype="float64")


@pytest.fixture(scope="session")
def settled_tank2d(tank2d):
    """The 2D tank after 2 s, with its frames (one compilation shared by several tests)."""
    scene, built = tank2d
    sim = jpbf.simulator_for(built.config)
    frames = list(sim.frames(built.params, built.state, 500, 25))
    return built, frames


def random_state(dim, n=60, n_static=15, spacing=0.02, seed=0, dtype="float64"):
    """A jittered lattice with some static particles, inside a box; float64 by default."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(n ** (1 / dim)))
    grid = np.stack(np.meshgrid(*[np.arange(side)] * dim, indexing="ij"), -1).reshape(-1, dim)[:n]
    x = 0.05 + spacing * (grid + rng.uniform(-0.3, 0.3, grid.shape))
    static = np.zeros(n, bool)
    static[rng.choice(n, n_static, replace=False)] = True
    v = rng.normal(0, 0.3, (n, dim)) * (~static)[:, None]
    return x, v, static
