"""Running a scene to a trajectory file: what `jpbf run` does, as a library call."""

from __future__ import annotations

import dataclasses
import signal
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import jax
import numpy as np

from jpbf import scene as scene_mod
from jpbf.errors import Interrupted, SimulationError, WriteError
from jpbf.io import TrajectoryError, TrajectoryWriter, stored_run
from jpbf.physics import diagnostics
from jpbf.simulate.rollout import simulator_for


@dataclasses.dataclass
class RunSummary:
    path: Path
    particles: int
    fluid_particles: int
    steps: int
    frames_written: int
    wall_seconds: float
    compile_seconds: float
    density_error_mean: float  # mean over frames of the per-frame mean compression
    density_error_max: float  # max over frames of the per-frame max compression
    reallocations: int
    warnings: list  # one line for each frame check that was off (`diagnostics.warnings`)


def enable_float64() -> None:
    """Switch JAX to 64-bit floats (must happen before any array is made)."""
    jax.config.update("jax_enable_x64", True)


def _check_precision(precision: str) -> None:
    if precision not in ("float32", "float64"):
        raise scene_mod.SceneError(f"precision must be float32 or float64, got {precision!r}")
    if precision == "float64" and not jax.config.jax_enable_x64:
        raise scene_mod.SceneError("float64 needs jax_enable_x64: call jpbf.enable_float64() first")


class _Interrupts:
    """Ctrl-C and SIGTERM unwind the run as KeyboardInterrupt, so the file is closed with what
    it has, but never in the middle of writing a frame: inside `frame_write()` the signal is
    held and raised as soon as the frame is complete."""

    def __init__(self):
        self.writing = False
        self.pending = None

    def _handler(self, signum, frame):
        if self.writing:
            self.pending = signum
            return
        raise Interrupted(signum)

    @contextmanager
    def installed(self):
        try:
            previous = {
                sig: signal.signal(sig, self._handler) for sig in (signal.SIGINT, signal.SIGTERM)
            }
        except ValueError:  # not the main thread: leave signals alone
            yield
            return
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    @contextmanager
    def frame_write(self):
        self.writing = True
        try:
            yield
        finally:
            self.writing = False
        if self.pending is not None:
            raise Interrupted(self.pending)


def _stopped_by(err: BaseException) -> str:
    """What stopped a run, for the file: the signal's name, SIGINT for a KeyboardInterrupt
    raised otherwise (Ctrl-C with no handler installed), else the exception's class."""
    if isinstance(err, Interrupted):
        return err.name
    if isinstance(err, KeyboardInterrupt):
        return "SIGINT"
    return err.__class__.__name__


class _Progress:
    """tqdm on a terminal, a plain line every ~10 % otherwise."""

    def __init__(self, total: int, start: int, enabled: bool):
        self.total, self.done, self.enabled = total, start, enabled
        self.bar = None
        self.started = time.perf_counter()
        self.first = start
        self.next_report = start
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=start, unit="step", dynamic_ncols=True)

    def prints(self, step: int) -> bool:
        """Whether `update(step)` prints a line (not a terminal's bar)."""
        return (
            self.enabled and self.bar is None and (step >= self.next_report or step == self.total)
        )

    def update(self, step: int, error: float) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(step - self.done)
            self.bar.set_postfix(density_error=f"{error:.2%}")
        elif step >= self.next_report or step == self.total:
            elapsed = time.perf_counter() - self.started
            rate = (step - self.first) / elapsed if elapsed > 0 else float("nan")
            left = (self.total - step) / rate if rate > 0 else float("nan")
            print(
                f"step {step}/{self.total}  {rate:.1f} steps/s  {left:.0f} s left  "
                f"density error {error:.2%}",
                file=sys.stderr,
                flush=True,
            )
            self.next_report = step + max(1, self.total // 10)
        self.done = step

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run(
    scene: scene_mod.Scene,
    out,
    precision: str = "float32",
    force: bool = False,
    resume: bool = False,
    progress: bool = True,
    xdmf: bool = False,
) -> RunSummary:
    """Simulate `scene` into the trajectory file `out`, or finish it with `resume`. With
    `xdmf`, an XDMF file beside it (`jpbf.io.export`) is rewritten after each block of frames
    written, so ParaView can follow the run.

    Frames are written as they come. Whatever stops the run (an error, Ctrl-C, SIGTERM)
    leaves the file readable with every frame written so far and `complete = false`.
    """
    _check_precision(precision)
    built = scene_mod.build(scene, dtype=precision)
    sim = simulator_for(built.config)
    params, state = built.params, built.state

    if resume:
        stored_scene, stored_precision = stored_run(out)  # compare before touching the file
        if stored_scene != scene.to_toml() or stored_precision != precision:
            raise TrajectoryError(
                f"'{out}' was written by another scene or precision; resume with the same scene, "
                "--set options and --precision"
            )
        writer = TrajectoryWriter.reopen(out)
    if resume and writer.frame_count() > 0:
        start_step, position, velocity, capacity, cell_capacity = writer.last_frame()
        from jpbf.physics import events

        state = events.resumed(state, position, velocity, start_step, built.config)
        neighbors = sim.allocate(state, capacity, cell_capacity or None)
    elif resume:  # killed before its first frame: the same file, started over
        start_step = 0
        neighbors = sim.allocate_run(state)
    else:
        writer = TrajectoryWriter.create(out, scene, built, precision, force=force)
        start_step = 0
        neighbors = sim.allocate_run(state)

    if xdmf:
        from jpbf.io.export import LiveXdmf

        writer.on_flush = LiveXdmf(out)
    t_start = time.perf_counter()
    bar = _Progress(scene.steps, start_step, progress)
    errors_mean, errors_max, reallocations, written, compile_seconds = [], [], 0, 0, None
    checks = {"leaks": [], "number_density": [], "expansion_mean": []}
    if resume:  # the summary covers the whole run, the frames before the resume too
        errors_mean += list(writer.series("density_error_mean"))
        errors_max += list(writer.series("density_error_max"))
        for name, values in checks.items():
            values += list(writer.series(name))
    changing = diagnostics.changing_groups(built.groups, scene.data, len(built.state.static))
    leak_map = diagnostics.LeakMap.build(
        built.state.position, built.state.static, built.config, changing
    )
    interrupts = _Interrupts()
    # Implicit bodies count their own leaks in the step (`bodies.leak_mask`), summed in the
    # state: a frame adds those of the steps since the one before.
    body_leaks = [0 if state.leaks is None else int(state.leaks)]

    def record(frame):
        nonlocal written, reallocations
        leaks = leak_map.count(frame.state.position)
        if frame.state.leaks is not None:
            leaks += int(frame.state.leaks) - body_leaks[0]
            body_leaks[0] = int(frame.state.leaks)
        frame = dataclasses.replace(frame, leaks=leaks)
        try:
            with interrupts.frame_write():
                writer.append(frame)
        except OSError as err:  # a full disk mid-run: the run failed, its input was fine
            raise WriteError(
                f"writing frame {frame.step} to '{out}' failed: {err.strerror or err}"
            ) from err
        written += 1
        reallocations += frame.reallocations
        errors_mean.append(frame.density_error_mean)
        errors_max.append(frame.density_error_max)
        for name, values in checks.items():
            values.append(getattr(frame, name))

    try:
        with interrupts.installed():
            if start_step == 0 and writer.frame_count() == 0:
                record(sim.frame_of(params, state, neighbors, 0))
            t_chunk = time.perf_counter()
            for frame in sim.frames(
                params, state, scene.steps, scene.save_every, start_step, neighbors
            ):
                if compile_seconds is None:
                    compile_seconds = time.perf_counter() - t_chunk
                record(frame)
                if bar.prints(frame.step):
                    writer.flush()  # what a progress line reports is on disk
                bar.update(frame.step, frame.density_error_mean)
    except SimulationError as err:
        try:
            writer.finish(complete=False, error=str(err))
        except OSError:
            if not isinstance(err, WriteError):
                raise
        raise
    except BaseException as err:
        writer.finish(complete=False, error=f"interrupted: {_stopped_by(err)}")
        raise
    finally:
        bar.close()
    try:
        writer.finish(complete=True)  # writes the frames still waiting in memory
    except OSError as err:
        raise WriteError(
            f"writing the last frames to '{out}' failed: {err.strerror or err}"
        ) from err
    static = np.asarray(built.state.static)
    return RunSummary(
        path=Path(out),
        particles=int(static.size),
        fluid_particles=int((~static).sum()),
        steps=scene.steps - start_step,
        frames_written=written,
        wall_seconds=time.perf_counter() - t_start,
        compile_seconds=compile_seconds or 0.0,
        density_error_mean=float(np.mean(errors_mean)) if errors_mean else float("nan"),
        density_error_max=float(np.max(errors_max)) if errors_max else float("nan"),
        reallocations=reallocations,
        warnings=scene_mod.thin_walls(scene.data) + diagnostics.warnings(checks),
    )
