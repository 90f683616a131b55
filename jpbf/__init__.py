"""jpbf: differentiable Position Based Fluids (Macklin & Müller 2013) in JAX."""

__version__ = "0.1.0"

from jpbf.inverse.fit import fit_trajectory
from jpbf.inverse.identify import identify
from jpbf.inverse.observe import Observation
from jpbf.io import Trajectory, TrajectoryError, TrajectoryWriter, read
from jpbf.physics.state import Config, Params, State, default_params, lattice_constants
from jpbf.scene import Built, Scene, SceneError, build, builtin_names, load, validate
from jpbf.simulate.rollout import (
    Frame,
    NeighborOverflowError,
    NonFiniteError,
    Rollout,
    SimulationError,
    Simulator,
    simulator_for,
)
from jpbf.simulate.runner import RunSummary, enable_float64, run
from jpbf.studies.sweep import sweep

__all__ = [
    "Built",
    "Config",
    "Frame",
    "NeighborOverflowError",
    "NonFiniteError",
    "Observation",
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
    "fit_trajectory",
    "identify",
    "lattice_constants",
    "load",
    "read",
    "run",
    "simulator_for",
    "sweep",
    "validate",
]
