"""jpbf: differentiable Position Based Fluids (Macklin & Müller 2013) in JAX."""

__version__ = "0.1.0"

from jpbf.io import Trajectory, TrajectoryError, TrajectoryWriter, read
from jpbf.rollout import (
    Frame,
    NeighborOverflowError,
    NonFiniteError,
    Rollout,
    SimulationError,
    Simulator,
    simulator_for,
)
from jpbf.runner import RunSummary, enable_float64, run
from jpbf.scene import Built, Scene, SceneError, build, builtin_names, load, validate
from jpbf.state import Config, Params, State, default_params, lattice_constants

__all__ = [
    "Built",
    "Config",
    "Frame",
    "NeighborOverflowError",
    "NonFiniteError",
    "Params",
    "Rollout",
    "RunSummary",
    "Scene",
    "SceneError",
    "SimulationError",
    "Simulator",
    "State",
    "Trajectory",
    "TrajectoryError",
    "TrajectoryWriter",
    "build",
    "builtin_names",
    "default_params",
    "enable_float64",
    "lattice_constants",
    "load",
    "read",
    "run",
    "simulator_for",
    "validate",
]
