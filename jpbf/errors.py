"""jpbf's exceptions, in one module that imports nothing of jpbf's: every message is one
line, fit for the command line's `error: ...`.

Bad input (exit status 2 on the command line) derives from ValueError; a run that cannot go
on (exit status 1) from SimulationError.
"""


class SceneError(ValueError):
    """Invalid scene input."""


class GeometryError(ValueError):
    """A mesh that cannot be used."""


class TrajectoryError(ValueError):
    """A file that is not a readable jpbf trajectory."""


class ObservationError(ValueError):
    """An observation file (front, height, occupancy) that cannot be used."""


class Interrupted(KeyboardInterrupt):
    """A run stopped by a signal (SIGINT, SIGTERM): the command exits with 128 + its number."""

    def __init__(self, signum: int):
        import signal

        self.signum = int(signum)
        self.name = signal.Signals(self.signum).name
        super().__init__(self.name)


class SimulationError(RuntimeError):
    """A run that cannot go on."""


class NonFiniteError(SimulationError):
    """A NaN or Inf appeared; `step` is the first step whose result was not finite."""

    def __init__(self, step: int, time: float):
        self.step = step
        super().__init__(f"non-finite position or velocity at step {step} (t = {time:.6g} s)")


class NeighborOverflowError(SimulationError):
    """A neighbour list ran out of slots where it cannot be repaired."""


class WriteError(SimulationError):
    """Writing the trajectory failed during the run (a full disk, a lost mount)."""


class GradientError(SimulationError):
    """A loss or gradient that cannot be trusted. `reason` is "overflowed" (a neighbour list
    ran out of slots, so neighbours were lost) or "non_finite"; `params` is where it happened."""

    def __init__(self, reason: str, params, message: str):
        self.reason, self.params = reason, params
        super().__init__(message)
