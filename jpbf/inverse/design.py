"""Design optimisation: the motion keys, gravity keys or parameters that maximise an
objective over a rollout, by gradient estimators that survive chaos and by gradient-free
baselines, all run by one harness and charged by wall time.

    scene = jpbf.load("pour.toml"); built = jpbf.build(scene)
    problem = Problem(built, parse_variables(["motion.0.keys.1-12.rotation=-150,0"]),
                      Inside(built.groups["wine"], lo=(0.44, 0.0), hi=(0.74, 0.15)),
                      steps=scene.steps)
    history = optimise(problem, "mixed", seconds=120, seed=0)

A design is a point u of the unit cube, one coordinate per `Variable` (its value is
low + u·(high − low)); the objective is maximised.

Methods (`METHODS`), each charged the rollouts it runs:

- "exact": ascent along the gradient through the whole rollout (one rollout a step);
- "clipped": the same with the gradient clipped where it flows back into each step's state
  (`Simulator.rollout(clip=...)`: not the exact gradient, but one that does not grow with the
  chaos of many steps);
- "restarts": the clipped ascent, restarted from a design drawn uniformly in the box once
  an ascent has gone `patience` steps without a new best of its own (the first from the
  scene's design): through a flow that many basins share, one ascent climbs its basin's
  local optimum within a few hundred steps, and the restarts spend the rest of the budget
  on other basins;
- "truncated": ascent along a truncated gradient with a critic: the rollout in windows of
  `every` steps, the state's gradient stopped at each window's start, and the sum over the
  windows of the gradient of the objective's critic at each window's end (an estimate of
  the objective from the state there: for `Inside`, the particles inside and those whose
  free flight lands in the box in the time left). Each window sees how the design moves
  the fluid within it, too few steps for the flow's chaos to grow; the critic carries that
  to the end (short horizons and a value function, as Xu et al. 2022, "Accelerated Policy
  Learning with Parallel Differentiable Simulation", with the critic given, not learned);
- "smoothed": the first-order estimate of the gradient of the Gaussian-smoothed objective
  E[f(u + σz)]: the mean of the exact gradients at `batch` perturbed designs, vmapped;
- "zeroth": the zeroth-order estimate of the same gradient from the same perturbed designs'
  values alone, E[(f(u + σz) − f̄) z]/σ;
- "mixed": the two combined with weights from their sample variances, falling back to the
  zeroth-order estimate where the first-order one lies outside its confidence region (the
  α-order estimator of Suh et al. 2022, "Do Differentiable Simulators Give Better Policy
  Gradients?": where the flow is chaotic or discontinuous the exact gradient is biased or
  has a huge variance, and the zeroth-order estimate is not);
- "mixed_clipped": the same with the clipped gradients of "clipped" as the first-order
  samples (biased, but of far smaller variance than the exact ones through a chaotic flow;
  the bias test still guards the mix);
- "random": designs drawn uniformly in the box, `batch` at a time;
- "cma": CMA-ES (the `cma` package) in the box, a population of `batch`;
- "cma_gradient": the same, each generation's population given one candidate along the
  clipped gradient at the distribution's mean (one gradient rollout a generation, injected
  as Hansen 2011, "Injecting External Solutions Into CMA-ES", describes: CMA-ES scales the
  direction to its own step and adapts to it when it pays).

The gradient methods step with Adam in the unit cube, projected onto it. Every design any
method evaluates counts toward its best so far.

Through a chaotic flow one rollout is one draw: a start moved by a ten-thousandth of a
spacing scores differently, and the best of a thousand draws is partly luck, more so the
more designs a method evaluates. `Evaluators.assess` scores a design over many such starts;
compare methods by their best designs' assessed means, not by their best single rollouts.
"""

from __future__ import annotations

import dataclasses
import re
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jpbf.errors import SceneError
from jpbf.physics import events
from jpbf.physics import neighbors as nbr
from jpbf.physics.state import Params, State
from jpbf.simulate.rollout import simulator_for

METHODS = (
    "exact",
    "clipped",
    "restarts",
    "truncated",
    "smoothed",
    "zeroth",
    "mixed",
    "mixed_clipped",
    "random",
    "cma",
    "cma_gradient",
)
GRADIENT_METHODS = (
    "exact", "clipped", "restarts", "truncated", "smoothed", "zeroth", "mixed", "mixed_clipped",
)  # fmt: skip

# The scene keys of parameters a design may set (`Params` fields; vectors take a component).
PARAMETER_KEYS = {
    "solver.relaxation": "relaxation",
    "physics.gravity": "gravity",
    "physics.scorr_k": "scorr_k",
    "physics.vorticity": "vorticity",
    "physics.viscosity": "viscosity",
    "physics.friction": "friction",
}


# ----------------------------------------------------------------------------- variables


@dataclasses.dataclass(frozen=True)
class Variable:
    """One design coordinate: a scene key (`motion.G.keys.K.rotation[.C]`,
    `motion.G.keys.K.translation.C`, `gravity_keys.K.value.C`, or a parameter such as
    `physics.viscosity` / `physics.gravity.C`) and its box."""

    key: str
    low: float
    high: float


def parse_variables(specs) -> list[Variable]:
    """Variables from `KEY=LO,HI` texts; a key's index may be a range `A-B` (inclusive),
    which gives one variable per index: `motion.0.keys.1-12.rotation=-150,0`."""
    out = []
    for spec in specs:
        key, sep, box = spec.partition("=")
        parts = box.split(",")
        if not sep or len(parts) != 2:
            raise SceneError(f"a design variable is KEY=LO,HI, got '{spec}'")
        try:
            low, high = float(parts[0]), float(parts[1])
        except ValueError:
            raise SceneError(f"'{spec}': LO and HI must be numbers") from None
        if not low < high:
            raise SceneError(f"'{spec}': LO must be below HI")
        match = re.search(r"\.(\d+)-(\d+)(\.|$)", key)
        if match is None:
            out.append(Variable(key.strip(), low, high))
            continue
        first, last = int(match.group(1)), int(match.group(2))
        if last < first:
            raise SceneError(f"'{spec}': the range {first}-{last} is empty")
        for k in range(first, last + 1):
            expanded = key[: match.start()] + f".{k}" + match.group(3) + key[match.end() :]
            out.append(Variable(expanded.strip(), low, high))
    names = [v.key for v in out]
    if len(set(names)) != len(names):
        raise SceneError("a design variable is given twice")
    if not out:
        raise SceneError("a design needs at least one variable")
    return out


def locate(key: str, params: Params) -> tuple[str, tuple]:
    """(Params field, index into it) of a variable's key; a SceneError naming what is wrong
    where the scene has no such entry."""
    parts = key.split(".")

    def whole(text):
        if not text.isdigit():
            raise SceneError(f"'{key}': indices must be whole numbers, not '{text}'")
        return int(text)

    if parts[0] == "motion" and len(parts) in (5, 6) and parts[2] == "keys":
        g, k, what = whole(parts[1]), whole(parts[3]), parts[4]
        field = {"rotation": "motion_rotation", "translation": "motion_translation"}.get(what)
        if field is None:
            raise SceneError(f"'{key}': a motion key's variable is rotation or translation")
        if what == "translation" and len(parts) != 6:
            raise SceneError(f"'{key}': name the translation's component (…translation.0)")
        index = (g, k, whole(parts[5]) if len(parts) == 6 else 0)
    elif parts[0] == "gravity_keys" and len(parts) == 4 and parts[2] == "value":
        field, index = "gravity_values", (whole(parts[1]), whole(parts[3]))
    else:
        field = PARAMETER_KEYS.get(".".join(parts[:2]))
        if field is None:
            known = ", ".join(PARAMETER_KEYS)
            raise SceneError(
                f"'{key}' is no design variable (motion.G.keys.K.rotation[.C], "
                f"motion.G.keys.K.translation.C, gravity_keys.K.value.C, or one of {known})"
            )
        index = tuple(whole(p) for p in parts[2:])
    value = getattr(params, field)
    if value is None:
        raise SceneError(f"'{key}': the scene has no {field.replace('_', ' ')}")
    shape = np.shape(value)
    if len(index) != len(shape) or any(not 0 <= i < n for i, n in zip(index, shape)):
        raise SceneError(f"'{key}': index {list(index)} is outside the scene's {list(shape)}")
    if field.startswith("motion_") and np.isinf(np.asarray(params.motion_times)[index[:2]]):
        raise SceneError(f"'{key}': motion {index[0]} has no key {index[1]}")
    return field, index


# ----------------------------------------------------------------------------- objectives


@dataclasses.dataclass(frozen=True)
class Inside:
    """The fraction of a group's particles inside the box [lo, hi] at the end, counted
    softly (a product of logistic steps `width` wide at the box's faces, default one
    spacing) so that it has a gradient. Maximised."""

    group: np.ndarray  # [N] bool
    lo: tuple
    hi: tuple
    width: float | None = None
    window: int = 1

    def __call__(self, state: State, spacing: float):
        return self._share(self._inside(state.position, spacing, range(len(self.lo))))

    def _inside(self, x, spacing, axes):
        """[N] soft indicators of x inside the box along `axes` (x's columns, in order)."""
        w = self.width or spacing
        inside = jnp.ones(x.shape[0], x.dtype)
        for j, d in enumerate(axes):
            a, b = self.lo[d], self.hi[d]
            inside = inside * jax.nn.sigmoid((x[:, j] - a) / w) * jax.nn.sigmoid((b - x[:, j]) / w)
        return inside

    def _share(self, per_particle):
        group = jnp.asarray(self.group)
        return jnp.sum(jnp.where(group, per_particle, 0.0)) / jnp.sum(group)

    def critic(self, state: State, spacing: float, remaining, gravity, fall=None):
        """What the objective will read, estimated from `state` with `remaining` seconds to
        go: the particles inside now, and of the others, those above the box whose free
        flight under the constant `gravity` ([dim], may be traced) comes down through the
        box's upper face inside its bounds within the time left (each counted softly: the
        face's logistic steps, and the landing time's over the time a particle takes to fall
        one step width from rest). `fall`, (axis, sign) of gravity's main component
        (`fall_direction`; from `gravity` itself where None). It ignores walls and the
        fluid's own pressure in flight."""
        inside, lands, _ = self.landing(state, spacing, remaining, gravity, fall)
        return self._share(inside + (1.0 - inside) * lands)

    def landing(self, state: State, spacing: float, remaining, gravity, fall=None):
        """`critic`'s parts, per particle ([N] each): soft inside now, soft landing in the
        box in time, and the free flight's time to the box's upper face (s)."""
        axis, sign = fall_direction(gravity) if fall is None else fall
        w = self.width or spacing
        x, v = state.position, state.velocity
        a = jnp.asarray(gravity, x.dtype)
        inside = self._inside(x, spacing, range(x.shape[1]))
        g = jnp.maximum(sign * a[axis], 1e-6)  # the fall's acceleration, > 0
        face = self.hi[axis] if sign < 0 else self.lo[axis]  # the face gravity falls onto
        height = -sign * (x[:, axis] - face)  # above the face, against gravity
        rise = -sign * v[:, axis]
        flight = (rise + jnp.sqrt(rise**2 + 2 * g * jnp.maximum(height, 0.0) + 1e-12)) / g
        others = [d for d in range(x.shape[1]) if d != axis]
        t = flight[:, None]
        touchdown = x[:, others] + v[:, others] * t + 0.5 * a[jnp.asarray(others)] * t**2
        lands = self._inside(touchdown, spacing, others) * jax.nn.sigmoid(height / w)
        lag = jnp.sqrt(2.0 * w / g)
        lands = lands * jax.nn.sigmoid((remaining - flight) / lag)
        return inside, lands, flight


def fall_direction(gravity) -> tuple[int, float]:
    """(axis, sign) of the largest component of `gravity` ([dim], or [K, dim] keys): the
    axis a critic's free flight falls along, and gravity's sign on it."""
    values = np.atleast_2d(np.asarray(gravity, float))
    row, axis = np.unravel_index(int(np.argmax(np.abs(values))), values.shape)
    if values[row, axis] == 0.0:
        raise SceneError("the truncated method's critic needs gravity")
    return int(axis), float(np.sign(values[row, axis]))


@dataclasses.dataclass(frozen=True)
class Calm:
    """Minus the group's mean kinetic energy per unit mass, ½|v|² in J/kg, averaged over the
    last `window` steps (a slosh moves energy between speed and height: averaged over part of
    a period, what is left of the motion). Maximised, so the calmest design wins."""

    group: np.ndarray
    window: int = 20

    def __call__(self, state: State, spacing: float):
        group = jnp.asarray(self.group)
        v2 = jnp.sum(state.velocity * state.velocity, axis=1)
        return -0.5 * jnp.sum(jnp.where(group, v2, 0.0)) / jnp.sum(group)


# ----------------------------------------------------------------------------- the problem


class Problem:
    """An objective over a rollout of a built scene as a function of a design u in the unit
    cube: `value(u)` (jittable, vmappable, differentiable) and its limits.

    The rollout's neighbour lists are allocated once, `headroom` times what the scene's own
    schedule needs: a design that compresses the fluid beyond that is reported as
    overflowed (its value is not counted)."""

    def __init__(self, built, variables, objective, steps: int, headroom: float = 2.0):
        self.built = built
        self.variables = list(variables)
        self.objective = objective
        self.sim = simulator_for(built.config)
        self.steps = int(steps)
        window = int(getattr(objective, "window", 1))
        if not 1 <= window <= self.steps:
            raise SceneError(f"the objective's window ({window}) must be 1 to {self.steps} steps")
        self.window = window
        self.located = [locate(v.key, built.params) for v in self.variables]
        self.low = np.array([v.low for v in self.variables])
        self.high = np.array([v.high for v in self.variables])
        state = built.state
        probe = self.sim.allocate_for(built.params, state, self.steps)
        self.neighbors = self.sim.allocate(
            state,
            int(np.ceil(headroom * nbr.capacity(probe))),
            int(np.ceil(headroom * nbr.cell_capacity(probe))) or None,
        )
        values = [np.asarray(getattr(built.params, f))[i] for f, i in self.located]
        self.scene_values = np.array(values, float)
        self.start = np.clip((self.scene_values - self.low) / (self.high - self.low), 0.0, 1.0)

    @property
    def dims(self) -> int:
        return len(self.variables)

    def values_of(self, u) -> np.ndarray:
        """A design's variables in their own units."""
        return self.low + np.clip(np.asarray(u, float), 0.0, 1.0) * (self.high - self.low)

    def params(self, u) -> Params:
        values = jnp.asarray(self.low) + jnp.asarray(u) * jnp.asarray(self.high - self.low)
        params = self.built.params
        changed: dict = {}
        for (field, index), value in zip(self.located, values):
            current = changed.get(field, getattr(params, field))
            changed[field] = current.at[index].set(value.astype(current.dtype))
        return dataclasses.replace(params, **changed)

    def value(self, u, clip=None, offset=None):
        """(objective, overflowed) of design u; `clip`, the rollout's per-step gradient clip;
        `offset`, [N, dim] metres added to the fluid's starting positions (static particles
        stay), for `Evaluators.assess`."""
        params = self.params(u)
        state, lists = self.sim.rollout(
            params, self._start(offset), self.neighbors, self.steps - self.window + 1, clip=clip
        )
        return self._read(params, state, lists)

    def _start(self, offset=None):
        """The scene's state, its fluid moved by `offset` ([N, dim] metres, or None)."""
        state = self.built.state
        if offset is None:
            return state
        moved = jnp.where(state.dynamic[:, None], offset.astype(state.position.dtype), 0.0)
        return dataclasses.replace(state, position=state.position + moved)

    def truncated(self, u, every: int, offset=None):
        """(surrogate, (objective, overflowed)) of design u, for the "truncated" method: the
        rollout in windows of `every` steps, each starting from a state whose gradient is
        stopped, and the surrogate the sum of the objective's critic at each window's end;
        its gradient is the sum of each window's own. The objective is the rollout's.
        `offset` as for `value`. The critic flies particles under the gravity of the step
        after each window (gravity keys included), along the axis of the scene's largest
        gravity component."""
        critic = getattr(self.objective, "critic", None)
        if critic is None:
            raise SceneError(f"{type(self.objective).__name__} has no critic for 'truncated'")
        if every < 1:
            raise ValueError(f"a window must be at least one step, not {every}")
        params = self.params(u)
        spacing, config = self.built.config.spacing, self.built.config
        fall = self.fall()
        span = self.steps - self.window + 1
        windows, rest = divmod(span, every)

        def window(carry, k, length):
            state, lists = carry
            state = jax.tree_util.tree_map(jax.lax.stop_gradient, state)
            state, lists = self.sim.rollout(params, state, lists, length)
            remaining = (self.steps - jnp.minimum(k * every + length, span)) * params.dt
            gravity = events.gravity(params, state, config)
            return (state, lists), critic(state, spacing, remaining, gravity, fall)

        carry = (self._start(offset), self.neighbors)
        carry, reads = jax.lax.scan(
            lambda c, k: window(c, k, every), carry, jnp.arange(windows, dtype=jnp.int32)
        )
        surrogate = jnp.sum(reads)
        if rest:
            carry, read = window(carry, windows, rest)
            surrogate = surrogate + read
        return surrogate, self._read(params, *carry)

    def fall(self) -> tuple[int, float]:
        """`fall_direction` of the scene's gravity, its keys included."""
        params = self.built.params
        keys = [] if params.gravity_values is None else [np.asarray(params.gravity_values)]
        return fall_direction(np.vstack([np.atleast_2d(np.asarray(params.gravity)), *keys]))

    def _read(self, params, state, lists):
        """(objective, overflowed) from the state at step `steps − window + 1`."""
        spacing = self.built.config.spacing
        total = self.objective(state, spacing)
        if self.window > 1:

            def body(carry, _):
                state, lists = carry
                state, lists = self.sim.step(params, state, lists)
                return (state, lists), self.objective(state, spacing)

            body = jax.checkpoint(body)
            (state, lists), later = jax.lax.scan(body, (state, lists), None, self.window - 1)
            total = (total + jnp.sum(later)) / self.window
        return total, nbr.overflowed(lists)

    def overrides(self, u) -> dict:
        """The scene overrides (`jpbf run --set`) that give design u: whole entries (a key's
        rotation or translation, a gravity key's value), as the scene file writes them."""
        params = self.params(jnp.asarray(np.clip(u, 0.0, 1.0), self.built.params.dt.dtype))
        out = {}
        for v, (field, index) in zip(self.variables, self.located):
            value = np.asarray(getattr(params, field), float)
            parts = v.key.split(".")
            if field.startswith("motion_"):
                out[".".join(parts[:5])] = value[index[:2]].tolist()
            elif field == "gravity_values":
                out[".".join(parts[:3])] = value[index[0]].tolist()
            elif index:  # a vector parameter's component
                out[".".join(parts[:2])] = value.tolist()
            else:
                out[v.key] = float(value)
        return out


# ----------------------------------------------------------------------------- estimators


def first_order(gradients: np.ndarray) -> tuple[np.ndarray, float]:
    """The mean of per-sample gradients [B, n] and the variance of that mean (the trace of
    its covariance)."""
    b = gradients.shape[0]
    mean = gradients.mean(axis=0)
    spread = float(np.sum(gradients.var(axis=0, ddof=1))) / b if b > 1 else np.inf
    return mean, spread


def zeroth_order(values: np.ndarray, noise: np.ndarray, sigma: float):
    """E[(f(u + σz) − f̄) z]/σ from values [B] at designs u + σ z [B, n], and the variance
    of that mean (the baseline f̄, the samples' mean, lowers the variance)."""
    b = values.shape[0]
    samples = (values - values.mean())[:, None] * noise / sigma
    mean = samples.mean(axis=0) * b / max(b - 1, 1)  # the mean baseline's own bias removed
    spread = float(np.sum(samples.var(axis=0, ddof=1))) / b if b > 1 else np.inf
    return mean, spread


def mixed(gradients, values, noise, sigma, confidence: float = 3.0) -> tuple[np.ndarray, float]:
    """The α-order estimate: α·first + (1 − α)·zeroth with α = v0/(v0 + v1), the weights that
    minimise the variance of two unbiased estimates; α = 0 where the first-order estimate
    lies further than `confidence` standard deviations from the zeroth-order one (it is then
    biased: a discontinuity, a chaotic gradient). Returns (estimate, α)."""
    g1, v1 = first_order(gradients)
    g0, v0 = zeroth_order(values, noise, sigma)
    if not np.all(np.isfinite(g1)) or not np.isfinite(v1):
        return g0, 0.0
    if np.sum((g1 - g0) ** 2) > confidence**2 * (v0 + v1):
        return g0, 0.0
    alpha = v0 / (v0 + v1) if v0 + v1 > 0 else 1.0
    return alpha * g1 + (1 - alpha) * g0, float(alpha)


# ----------------------------------------------------------------------------- the harness


@dataclasses.dataclass
class History:
    """What one method's run evaluated: per design, the seconds since the start (compiling
    excluded), the rollouts so far, its value (NaN where the lists overflowed) and the best
    so far; and the best design."""

    method: str
    seed: int
    seconds: list = dataclasses.field(default_factory=list)
    rollouts: list = dataclasses.field(default_factory=list)
    value: list = dataclasses.field(default_factory=list)
    best: list = dataclasses.field(default_factory=list)
    best_design: np.ndarray | None = None
    mean_design: np.ndarray | None = None  # CMA-ES: its distribution's mean at the end
    alphas: list = dataclasses.field(default_factory=list)
    compile_seconds: float = 0.0

    def record(self, start, designs, values, overflowed):
        now = time.perf_counter() - start
        for u, value, over in zip(designs, values, overflowed):
            value = float("nan") if over or not np.isfinite(value) else float(value)
            best = self.best[-1] if self.best else -np.inf
            if np.isfinite(value) and value > best:
                best, self.best_design = value, np.array(u, float)
            self.seconds.append(now)
            self.rollouts.append(len(self.rollouts) + 1)
            self.value.append(value)
            self.best.append(best)

    def as_dict(self) -> dict:
        """The history as JSON-ready lists (values to 7 significant digits, times to ms)."""
        return dict(
            method=self.method,
            seed=self.seed,
            compile_seconds=round(self.compile_seconds, 2),
            seconds=[round(s, 3) for s in self.seconds],
            value=_significant(self.value),
            best=_significant(self.best),
            best_design=None if self.best_design is None else self.best_design.tolist(),
            mean_design=None if self.mean_design is None else self.mean_design.tolist(),
            alphas=_significant(self.alphas),
        )


def _significant(values, digits: int = 7) -> list:
    return [float(f"{v:.{digits}g}") for v in values]


@dataclasses.dataclass(frozen=True)
class Assessment:
    """One design's objective over starts whose fluid is moved by a tiny random offset:
    through a chaotic flow a single rollout is one draw of many, and the best of thousands
    of draws is partly luck. `mean` is what the design scores; `standard_error`, of that
    mean; `values`, every draw's (NaN where the lists overflowed)."""

    mean: float
    standard_error: float
    values: np.ndarray
    jitter: float  # the offsets' standard deviation, in spacings

    def as_dict(self) -> dict:
        return dict(
            mean=float(f"{self.mean:.7g}"),
            standard_error=float(f"{self.standard_error:.3g}"),
            draws=len(self.values),
            jitter_spacings=self.jitter,
            values=_significant(self.values),
        )


class Evaluators:
    """The jitted, vmapped calls one problem's methods share (compiled once per batch size):
    values of a batch of designs, and values and gradients of a batch."""

    def __init__(self, problem: Problem, clip: float = 1.0, every: int = 20):
        self.problem = problem
        dtype = problem.built.params.dt.dtype
        self.dtype = dtype
        self._values = jax.jit(jax.vmap(problem.value))
        self._perturbed = jax.jit(
            jax.vmap(lambda u, offset: problem.value(u, None, offset), in_axes=(None, 0))
        )
        grad = jax.value_and_grad(lambda u, c: problem.value(u, c), has_aux=True)
        self._exact = jax.jit(jax.vmap(lambda u: grad(u, None)))
        self._clipped = jax.jit(jax.vmap(lambda u: grad(u, jnp.asarray(clip, dtype))))
        surrogate = jax.grad(lambda u: problem.truncated(u, every), has_aux=True)
        self._truncated = jax.jit(jax.vmap(lambda u: surrogate(u)[::-1]))

    def values(self, designs):
        value, over = self._values(jnp.asarray(designs, self.dtype))
        return np.asarray(value, float), np.asarray(over, bool)

    def gradients(self, designs, clipped: bool = False, truncated: bool = False):
        """(values, overflowed, gradients) of a batch of designs: the exact gradients, the
        clipped ones, or (`truncated`) those of the "truncated" method's surrogate."""
        call = self._truncated if truncated else self._clipped if clipped else self._exact
        (value, over), grad = call(jnp.asarray(designs, self.dtype))
        return np.asarray(value, float), np.asarray(over, bool), np.asarray(grad, float)

    def assess(self, u, draws: int = 16, jitter: float = 1e-4, seed: int = 0) -> Assessment:
        """Design u's objective from `draws` starts, the fluid's positions moved by normal
        offsets of `jitter` spacings (far below any tolerance a design is built to, above
        float32's rounding). The same seed gives every design the same starts, so that two
        designs' assessments differ by the designs, not by the draws."""
        state = self.problem.built.state
        rng = np.random.default_rng(seed)
        scale = jitter * self.problem.built.config.spacing
        chunk = min(draws, 8)  # a few starts at a time: memory bounded, one compilation
        padded = -(-draws // chunk) * chunk
        offsets = scale * rng.standard_normal((padded, *state.position.shape))
        u = jnp.asarray(np.clip(u, 0.0, 1.0), self.dtype)
        values = []
        for k in range(0, padded, chunk):
            value, over = self._perturbed(u, jnp.asarray(offsets[k : k + chunk], self.dtype))
            values += [np.nan if o else float(v) for v, o in zip(value, over)]
        values = np.array(values[:draws])
        kept = values[np.isfinite(values)]
        mean = float(kept.mean()) if kept.size else float("nan")
        error = float(kept.std(ddof=1) / np.sqrt(kept.size)) if kept.size > 1 else float("nan")
        return Assessment(mean, error, values, jitter)


def optimise(
    problem: Problem,
    method: str,
    seconds: float | None = None,
    rollouts: int | None = None,
    seed: int = 0,
    batch: int = 4,
    sigma: float = 0.05,
    learning_rate: float = 0.05,
    clip: float = 1.0,
    evaluators: Evaluators | None = None,
    start=None,
    patience: int = 20,
    every: int = 20,
) -> History:
    """Run one method until `seconds` of wall time (compiling excluded) or `rollouts`
    evaluated designs, whichever comes first. Returns its `History`. `every`: the
    "truncated" method's window in steps (with `evaluators` given, theirs)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, not {method!r}")
    if seconds is None and rollouts is None:
        raise ValueError("give a budget: seconds, rollouts or both")
    evaluators = evaluators or Evaluators(problem, clip, every)
    if method in ("cma", "cma_gradient"):
        import cma  # imported before the clock starts
    rng = np.random.default_rng(seed)
    history = History(method, seed)
    u0 = np.array(problem.start if start is None else start, float)
    n = problem.dims
    single = method in ("exact", "clipped", "restarts", "truncated")  # one design a step
    kind = dict(clipped=method in ("clipped", "restarts", "mixed_clipped"))
    if method == "truncated":
        kind = dict(truncated=True)
    width = 1 if single else batch
    # Compile (and warm) the calls this method uses before the clock starts.
    t0 = time.perf_counter()
    warm = np.repeat(u0[None], width, axis=0)
    if method in ("random", "cma", "zeroth"):
        evaluators.values(warm)
    elif method == "cma_gradient":
        evaluators.values(warm)
        evaluators.gradients(u0[None], clipped=True)
    else:
        evaluators.gradients(warm, **kind)
    history.compile_seconds = time.perf_counter() - t0

    start_clock = time.perf_counter()

    def spent():
        over_time = seconds is not None and time.perf_counter() - start_clock >= seconds
        over_count = rollouts is not None and len(history.value) + width > rollouts
        return over_time or over_count

    if method == "random":
        while not spent():
            designs = rng.uniform(0.0, 1.0, (batch, n))
            values, over = evaluators.values(designs)
            history.record(start_clock, designs, values, over)
        return history
    if method in ("cma", "cma_gradient"):
        options = {"bounds": [0.0, 1.0], "popsize": batch, "seed": seed + 1, "verbose": -9}
        es = cma.CMAEvolutionStrategy(u0, 0.3, options)
        while not spent():
            if method == "cma_gradient":
                mean = np.clip(np.asarray(es.mean, float), 0.0, 1.0)
                value, over, grads = evaluators.gradients(mean[None], clipped=True)
                history.record(start_clock, mean[None], value, over)
                g = grads[0]
                norm = float(np.linalg.norm(g))
                if not over[0] and np.isfinite(norm) and norm > 0:
                    es.inject([mean + g / norm])  # a direction: CMA-ES sets its length
                if spent():
                    break
            designs = np.asarray(es.ask())
            values, over = evaluators.values(designs)
            history.record(start_clock, designs, values, over)
            worst = np.nanmin(values[~over]) if np.any(~over) else 0.0
            es.tell(list(designs), [-(v if np.isfinite(v) else worst) for v in values])
        history.mean_design = np.clip(np.asarray(es.mean, float), 0.0, 1.0)
        return history
    # Gradient ascent with Adam, projected onto the cube.
    u, m, v = u0.copy(), np.zeros(n), np.zeros(n)
    beta1, beta2 = 0.9, 0.999
    step = 0
    run_best, since_best = -np.inf, 0  # `restarts`: this ascent's best, steps since it rose
    while not spent():
        if single:
            values, over, grads = evaluators.gradients(u[None], **kind)
            history.record(start_clock, u[None], values, over)
            g = grads[0]
            failed = over[0] or not np.all(np.isfinite(g))
            if method == "restarts":
                if not failed and values[0] > run_best:
                    run_best, since_best = float(values[0]), 0
                else:
                    since_best += 1
                if failed or since_best >= patience:  # a new ascent from a random design
                    u, m, v = rng.uniform(0.0, 1.0, n), np.zeros(n), np.zeros(n)
                    step, run_best, since_best = 0, -np.inf, 0
                    continue
            elif failed:
                break
        else:
            noise = rng.standard_normal((batch, n))
            designs = np.clip(u + sigma * noise, 0.0, 1.0)
            if method == "zeroth":
                values, over = evaluators.values(designs)
                grads = None
            else:
                values, over, grads = evaluators.gradients(designs, **kind)
            history.record(start_clock, designs, values, over)
            keep = ~over & np.isfinite(values)
            if keep.sum() < 2:
                break
            values, noise = values[keep], noise[keep]
            if method == "smoothed":
                g, _ = first_order(grads[keep])
            elif method == "zeroth":
                g, _ = zeroth_order(values, noise, sigma)
            else:
                g, alpha = mixed(grads[keep], values, noise, sigma)
                history.alphas.append(alpha)
            if not np.all(np.isfinite(g)):
                break
        step += 1
        m = beta1 * m + (1 - beta1) * g
        v = beta2 * v + (1 - beta2) * g * g
        m_hat, v_hat = m / (1 - beta1**step), v / (1 - beta2**step)
        u = np.clip(u + learning_rate * m_hat / (np.sqrt(v_hat) + 1e-12), 0.0, 1.0)
    return history


def compare(
    problem: Problem,
    methods,
    seconds: float,
    seeds=(0,),
    report: Callable[[History], None] | None = None,
    **options,
) -> list[History]:
    """Every method from every seed on one problem at the same wall-time budget, sharing
    the compiled calls."""
    evaluators = Evaluators(problem, options.pop("clip", 1.0), options.get("every", 20))
    out = []
    for seed in seeds:
        for method in methods:
            history = optimise(
                problem, method, seconds, None, seed, evaluators=evaluators, **options
            )
            out.append(history)
            if report is not None:
                report(history)
    return out
