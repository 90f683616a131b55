"""Identification that does not depend on a good start: a design over the parameter box,
local L-BFGS-B fits from its best points, horizon continuation, Gauss–Newton standard
errors, and checks that say when a fit has not found the answer (docs/fitting.md).

In the order `identify` runs them:

1. **Design.** The loss at a Sobol, Latin-hypercube or grid design over the box (log space for
   positive parameters), forward only, in vmapped batches; one batch gives the loss at every
   horizon (each prefix of the observation times).
2. **First horizon.** The shortest horizon stage whose landscape is smooth at the design's
   best point there (`smoothness`). Over a long horizon a free-surface flow is chaotic:
   small changes decorrelate it, the loss is rough, and a local fit stops in any basin.
3. **Local fits** (L-BFGS-B on value and gradient, `fit.minimize_flat`) from the best few
   design points on that horizon; the best is then refitted on each longer stage while the
   landscape stays smooth there and its result still fits the stage before within that
   stage's noise (`earlier_fit`): a continuation may add what a longer horizon sees, not
   trade away what the shorter one had fitted.
4. **Standard errors** from the Gauss–Newton approximation: cov = σ² (JᵀJ)⁻¹, J the
   residuals' Jacobian (forward mode) at the result and σ² = |r|²/(M − p).
5. **Checks**: the residual against the noise (or a tenth of the observation's spread), a
   smooth landscape and a local minimum where the fit stopped, every value known to 10 % (one
   standard error), and none on a bound of the box. `success` holds only if all pass;
   `reason` says what failed.

The loss is the mean square residual over the observation's scale squared (its standard
deviation, or the spacing for positions): dimensionless, 1 meaning no better than a
constant. L-BFGS-B sees it over its value at each fit's start, so its tolerances are relative.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time as clock
from math import inf
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jpbf.errors import GradientError, ObservationError, SceneError
from jpbf.inverse import fit as local
from jpbf.inverse.observe import UNITS, Observation, Operator
from jpbf.physics.neighbors import overflowed
from jpbf.physics.state import Params, State
from jpbf.simulate.rollout import GROWTH, HEADROOM

# Parameter boxes, in the scene's units, where `--bounds` names none. Relative to the start
# for the two whose scale is the scene's own.
DEFAULT_BOUNDS = {
    "solver.dt": ("x", 0.5, 2.0),
    "solver.relaxation": (1e-3, 10.0),
    "physics.gravity": (-20.0, 20.0),
    "physics.rest_density": ("x", 0.5, 2.0),
    "physics.scorr_k": (1e-4, 0.1),
    "physics.scorr_n": (1.0, 8.0),
    "physics.scorr_dq": (0.05, 0.5),
    "physics.vorticity": (1e-4, 0.3),
    "physics.viscosity": (1e-4, 0.3),
}
DESIGNS = ("sobol", "lhs", "grid")


def default_bounds(key: str, start) -> tuple[float, float]:
    spec = DEFAULT_BOUNDS[key]
    if spec[0] == "x":
        value = float(np.max(np.abs(np.atleast_1d(start))))
        return spec[1] * value, spec[2] * value
    return spec


# ----------------------------------------------------------------------------- targets


@dataclasses.dataclass
class Target:
    """What a fit compares with: values observed at given steps, and the operator that
    measures them on simulated particles.

    Attributes:
      operator: `op(position, fluid)` -> one time's values (an `observe.Operator`, or the
        fluid positions for a trajectory target).
      steps: [T] int, the step of each observation time (time / dt, rounded).
      values: [T, ...] the observed values.
      scale: the loss's scale (the values' standard deviation; the spacing for positions).
      kind, units: for reports.
      noise: the observation noise's standard deviation, where known.
      rounding: the largest |time − step·dt| (s) the step grid made.
    """

    operator: Callable
    steps: np.ndarray
    values: np.ndarray
    scale: float
    kind: str
    units: str
    noise: float | None = None
    rounding: float = 0.0

    def prefix(self, count: int) -> "Target":
        return dataclasses.replace(self, steps=self.steps[:count], values=self.values[:count])


def observation_target(obs: Observation, config, dt: float) -> Target:
    """A `Target` for an observation file under a scene's `Config` and time step."""
    if obs.dim is not None and obs.dim != config.dim:
        raise ObservationError(f"the observation is {obs.dim}D and the scene {config.dim}D")
    steps = np.rint(obs.time / dt).astype(int)
    if len(np.unique(steps)) != len(steps):
        raise ObservationError(
            f"two observation times fall on one step of dt = {dt:g} s; use a smaller dt"
        )
    operator = Operator.of(obs, config.spacing)
    scale = float(np.std(obs.values))
    if not scale > 0:
        raise ObservationError("the observation does not change over its times: nothing to fit")
    return Target(
        operator,
        steps,
        np.asarray(obs.values, float),
        scale,
        obs.kind,
        UNITS[obs.kind],
        obs.noise,
        float(np.max(np.abs(obs.time - steps * dt))),
    )


def measured(
    sim, params: Params, state: State, neighbors, target: Target, checkpoint="step", count=None
):
    """The target's operator at each observation step of a rollout from `state`: an array
    [T, ...] and the final neighbour lists. One scan over frames of the steps' common
    divisor, each a checkpointed rollout, so memory grows with frames, not steps.

    With `count` (may be traced), the frames after the `count`-th observation time are
    not run (the values there repeat the last one computed): one compilation serves every
    prefix of the target, where a static prefix compiles once per horizon."""
    steps = [int(s) for s in target.steps]
    every = math.gcd(*[s for s in steps if s > 0]) if any(steps) else 1
    frames = max(steps) // every
    if count is not None:  # how many frames the first `count` times need
        needed = jnp.asarray(np.asarray(steps) // every, jnp.int32)[count - 1]

    def observe(s):
        return target.operator(s.position, jnp.logical_not(s.static))

    def rollout(carry):
        return sim.rollout(params, *carry, every, checkpoint=checkpoint)

    def frame(carry, k):
        if count is None:
            carry = rollout(carry)
        else:
            carry = jax.lax.cond(k < needed, rollout, lambda c: c, carry)
        return carry, observe(carry[0])

    first = observe(state)
    if frames == 0:
        return first[None], neighbors
    (_, final), values = jax.lax.scan(
        jax.checkpoint(frame), (state, neighbors), jnp.arange(frames, dtype=jnp.int32)
    )
    values = jnp.concatenate([first[None], values])
    return values[jnp.asarray(steps) // every], final


# ----------------------------------------------------------------------------- design


def design(kind: str, points: int, dims: int, seed: int = 0) -> np.ndarray:
    """`points` points in the unit cube [0, 1]^dims (a grid uses the nearest count per axis)."""
    from scipy.stats import qmc

    if kind == "sobol":
        m = max(0, int(math.ceil(math.log2(max(points, 1)))))
        return qmc.Sobol(dims, scramble=True, seed=seed).random_base2(m)[:points]
    if kind == "lhs":
        return qmc.LatinHypercube(dims, seed=seed).random(points)
    if kind == "grid":
        per = max(2, int(round(points ** (1.0 / dims))))
        axis = (np.arange(per) + 0.5) / per
        return np.stack(np.meshgrid(*([axis] * dims), indexing="ij"), -1).reshape(-1, dims)
    raise SceneError(f"unknown design '{kind}'; choose one of {', '.join(DESIGNS)}")


@dataclasses.dataclass
class Result:
    """What `identify` found, stage by stage (written to FIT.json by `jpbf fit`)."""

    values: dict
    params: Params
    loss: float
    rms: float
    standard_errors: dict
    success: bool
    reason: str
    stages: dict
    checks: dict
    evaluations: int
    seconds: float


class Identification:
    """The machinery of one fit: a target, a start, the fitted names and their box.

    `names` are Params fields; `box` maps each to (low, high) in its own units.
    """

    def __init__(self, sim, state: State, start: Params, target: Target, names, box):
        self.sim, self.state, self.start, self.target = sim, state, start, target
        self.names, self.box = list(names), box
        self.x0, self.shapes = local._flatten(start, self.names)
        self.dtype = jnp.result_type(start.dt)
        lows, highs = [], []
        for name, shape in zip(self.names, self.shapes):
            low, high = box[name]
            size = int(np.prod(shape)) if shape else 1
            if name not in local.SIGNED:
                low, high = math.log(low), math.log(high)
            lows += [low] * size
            highs += [high] * size
        self.low, self.high = np.array(lows), np.array(highs)
        self.evaluations = 0
        self.grow = HEADROOM
        self._sized = None  # (slots, cells) the whole horizon needs at the start

    # -- parameters as flat vectors (log space for positive fields) --

    def params_of(self, x) -> Params:
        return local._unflatten(jnp.asarray(x, self.dtype), self.start, self.names, self.shapes)

    def values_of(self, x) -> dict:
        p = self.params_of(x)
        return {n: np.asarray(getattr(p, n)).tolist() for n in self.names}

    # -- neighbour lists sized by a forward run, grown on overflow --

    def lists(self):
        """Lists for the whole horizon from the start, for every stage: one shape, so one
        compilation of each loss serves every prefix (a prefix needs no more than the whole
        run; the native passes stop at a row's padding, so spare slots cost them little)."""
        if self._sized is None:
            steps = max(int(self.target.steps[-1]), 1)
            self._sized = self.sim.horizon_capacities(self.params_of(self.x0), self.state, steps)
        return self.sim.allocate_horizon(self.state, self._sized, self.grow)

    def enlarge(self):
        self.grow *= GROWTH

    # -- losses, each compiled once per list capacity (the horizon is traced) --

    def residuals(self, params, neighbors, count=None, sim=None):
        """([T·M] residuals over the scale, final lists): those of the first `count` times
        (may be traced) and zeros after them; every time's where `count` is None. `sim`:
        another Simulator of the same scene (default this fit's)."""
        target = self.target
        sim = self.sim if sim is None else sim
        got, final = measured(sim, params, self.state, neighbors, target, count=count)
        r = (got - jnp.asarray(target.values, self.dtype)) / target.scale
        if count is not None:
            kept = jnp.arange(len(target.steps)) < count
            r = jnp.where(kept.reshape((-1,) + (1,) * (r.ndim - 1)), r, 0)
        return r.ravel(), final

    def loss_floor(self, loss: float, count: int) -> float:
        """How much the loss over `count` times moves from rounding alone, near `loss`:
        residuals are known to about 30 ε of the observed values (ε the precision's
        machine epsilon; a rollout's rounding grows with its steps, within a few tens of
        ε over a smooth horizon), so L = mean r² moves by about e² + 2 e √L."""
        values = np.asarray(self.target.values[:count], float) / self.target.scale
        e = 30 * float(jnp.finfo(self.dtype).eps) * math.sqrt(float(np.mean(values**2)))
        return e * e + 2 * e * math.sqrt(max(loss, 0.0))

    def loss_x(self, x, neighbors, count):
        """(the mean square residual over the first `count` times, final lists)."""
        r, final = self.residuals(self.params_of(x), neighbors, count)
        per_time = r.size // len(self.target.steps)
        return jnp.sum(r**2) / (count * per_time), final

    @functools.cached_property
    def _batched(self):
        total = len(self.target.steps)

        def batched(xs, neighbors):
            def one(x):
                r, final = self.residuals(self.params_of(x), neighbors)
                return jnp.mean(r.reshape(total, -1) ** 2, axis=1), jnp.any(overflowed(final))

            return jax.vmap(one)(xs)

        return jax.jit(batched)

    @functools.cached_property
    def _checked(self):
        def checked(x, neighbors, count):
            return local.checked_value_and_grad(lambda y: self.loss_x(y, neighbors, count))(x)

        return jax.jit(checked)

    @functools.cached_property
    def _jacobian(self):
        # Forward mode: p tangents through the rollout, where reverse mode would take one
        # pass per residual; the compiled calls then take the pure-JAX JVP.
        from jpbf.simulate.rollout import simulator_for

        forward = simulator_for(dataclasses.replace(self.sim.config, derivatives="forward"))

        def jacobian(x, neighbors, count):
            def of_x(y):
                return self.residuals(self.params_of(y), neighbors, count, sim=forward)[0]

            return of_x(x), jax.jacfwd(of_x)(x)

        return jax.jit(jacobian)

    def jacobian(self, x, count: int):
        """(residuals [M], their Jacobian [M, p] by forward mode) at the flat point `x` on
        the first `count` observation times; rows are time-major (M = count × values)."""
        r, jac = self._jacobian(jnp.asarray(x, self.dtype), self.lists(), np.int32(count))
        rows = count * (r.size // len(self.target.steps))  # the zeros after them dropped
        return np.asarray(r[:rows], float), np.asarray(jac[:rows], float)

    def batch_profiles(self, xs, batch: int = 8) -> np.ndarray:
        """[len(xs), T] mean square residual at each observation time, over the whole
        horizon, for each row of `xs` (vmapped batches; the loss of a prefix of c times is
        the mean of the first c). Members whose lists overflowed are rerun with larger ones,
        and read +inf if they still overflow."""
        xs = np.asarray(xs, float)
        total = len(self.target.steps)
        out = np.full((len(xs), total), np.inf)
        todo = np.arange(len(xs))
        for _ in range(4):
            neighbors = self.lists()
            again = []
            for i in range(0, len(todo), batch):
                chunk = todo[i : i + batch]
                fill = np.repeat(xs[chunk[-1:]], batch - len(chunk), 0)
                padded = jnp.asarray(np.concatenate([xs[chunk], fill]), self.dtype)
                value, flag = self._batched(padded, neighbors)
                value, flag = np.asarray(value)[: len(chunk)], np.asarray(flag)[: len(chunk)]
                self.evaluations += len(chunk)
                good = chunk[~flag]
                out[good] = np.where(np.isfinite(value[~flag]), value[~flag], np.inf)
                again += list(chunk[flag])
            if not again:
                break
            todo = np.array(again)
            self.enlarge()
        return out

    def batch_losses(self, xs, count) -> np.ndarray:
        """The loss over the first `count` times at each row of `xs`."""
        return self.batch_profiles(xs)[:, :count].mean(axis=1)

    def local_fit(self, x, count, max_iterations):
        """L-BFGS-B from `x` on the first `count` observation times; overflow repaired by
        larger lists, carried on from the last accepted values; a step to values whose
        rollout is not finite ends the fit at the last accepted values (success False, the
        message says where). Returns (x, FitResult)."""
        box = local.box_of(self.names, self.shapes, self.box)
        history, grad_norms = [], []
        for _ in range(6):
            neighbors = self.lists()
            start = float(self.batch_losses(np.asarray(x, float)[None], count)[0])
            try:
                result = local.minimize_flat(
                    lambda y: self._checked(y, neighbors, np.int32(count)),
                    np.asarray(x, float),
                    self.start,
                    self.names,
                    box,
                    max(1, max_iterations - len(history)),
                    # Relative tolerances: L-BFGS-B sees the loss over its value at the start.
                    scale=start if np.isfinite(start) and start > 0 else 1.0,
                )
            except GradientError as err:
                if err.reason == "non_finite":
                    return self._stopped(err, history, grad_norms)
                if err.reason != "overflowed":
                    raise
                history += err.loss_history
                grad_norms += err.grad_norm_history
                self.evaluations += err.evaluations
                x = local._flatten(err.last_accepted, self.names)[0]
                self.enlarge()
                continue
            self.evaluations += result.evaluations
            result.loss_history[:0], result.grad_norm_history[:0] = history, grad_norms
            return local._flatten(result.params, self.names)[0], result
        raise GradientError("overflowed", self.params_of(x), "neighbour lists kept overflowing")

    def _stopped(self, err: GradientError, history, grad_norms):
        """(x, FitResult) at the last values a local fit accepted before an evaluation
        that was not finite."""
        self.evaluations += err.evaluations
        x = local._flatten(err.last_accepted, self.names)[0]
        return x, local.FitResult(
            values=self.values_of(x),
            params=err.last_accepted,
            loss_history=history + err.loss_history,
            grad_norm_history=grad_norms + err.grad_norm_history,
            success=False,
            message=f"stopped before an evaluation that was not finite ({err})",
            evaluations=err.evaluations,
        )


# The default horizon stages: fractions of the observation times, shortest first.
HORIZONS = (0.25, 0.5, 0.75, 1.0)


def stage_counts(steps: np.ndarray, horizons) -> list[int]:
    """Observation counts of the horizon stages: each fraction of the times, at least two
    (one after t = 0 carries information), increasing, the last all of them."""
    total = len(steps)
    least = min(total, 2 if steps[0] == 0 else 1)
    counts = {max(least, min(total, int(round(f * total)))) for f in horizons}
    return sorted(counts | {total})


def identify(
    ident: Identification,
    design_kind: str = "sobol",
    design_points: int | None = None,
    starts: int = 3,
    horizons=HORIZONS,
    max_iterations: int = 30,
    seed: int = 0,
    report: Callable[[str], None] | None = None,
) -> Result:
    """Design and local fits on the first horizon stage, then continuation through the
    longer ones, stopping where the landscape turns rough; standard errors and checks at
    the longest smooth stage.

    `horizons` are fractions of the observation times. `design_points` 0 skips the design
    (one local fit from the start, through the same stages).
    """
    say = report or (lambda line: None)
    t0, evaluations = clock.perf_counter(), ident.evaluations
    steps = ident.target.steps
    counts = stage_counts(steps, horizons)
    dims = len(ident.x0)
    points = 16 * 2 ** max(0, dims - 1) if design_points is None else design_points
    stages: dict = {"horizons": [int(steps[c - 1]) for c in counts]}

    # The first stage: the shortest horizon whose landscape is smooth at the design's best
    # point there; continuation then follows that basin to longer horizons while they stay
    # smooth (a chaotic horizon is rough, and a local fit on it stops in any basin).
    first, candidates = counts[0], [np.array(ident.x0, float)]
    if points > 0:
        unit = design(design_kind, points, dims, seed)
        xs = ident.low + unit * (ident.high - ident.low)
        profiles = ident.batch_profiles(xs)
        tried = {}
        for count in counts:
            losses = profiles[:, :count].mean(axis=1)
            best_x = xs[int(np.argmin(losses))]
            verdict = smoothness(ident, best_x, [count])[count]
            tried[int(steps[count - 1])] = verdict["ok"]
            if verdict["ok"]:
                first = count
                break
        losses = profiles[:, :first].mean(axis=1)
        order = np.argsort(losses)
        candidates = [xs[i] for i in order[:starts] if np.isfinite(losses[i])]
        if not candidates:
            raise GradientError("overflowed", ident.start, "no design point could be evaluated")
        stages["design"] = {
            "kind": design_kind,
            "points": int(len(xs)),
            "smooth_by_steps": tried,
            "steps": int(steps[first - 1]),
            "overflowed": int(np.sum(~np.isfinite(losses))),
            "best": [
                {"values": ident.values_of(xs[i]), "loss": float(losses[i])} for i in order[:starts]
            ],
        }
        say(
            f"design: {len(xs)} {design_kind} points; first stage {steps[first - 1]} steps "
            f"(smooth there), best loss {losses[order[0]]:.4g} at "
            f"{_shown(ident.values_of(xs[order[0]]))}"
        )
    # Local fits from the best starts; where the best of them stops on a landscape that is
    # not smooth there (flat: the horizon does not see a parameter yet; or rough), the
    # starts are ranked again, and fitted, on the next horizon.
    stages["starts"] = []
    for count in [c for c in counts if c >= first]:
        if points > 0 and count != first:
            losses = profiles[:, :count].mean(axis=1)
            candidates = [xs[i] for i in np.argsort(losses)[:starts] if np.isfinite(losses[i])]
        runs = []
        for k, x in enumerate(candidates):
            x, result, smooth, restarts = _settled(ident, x, count, max_iterations)
            loss = smooth["loss"]
            runs.append(
                {
                    "start": k,
                    "x": x,
                    "loss": loss,
                    "result": result,
                    "smooth": smooth,
                    "restarts": restarts,
                    "count": count,
                }
            )
            say(
                f"start {k + 1}/{len(candidates)}: loss {loss:.4g} over {steps[count - 1]} "
                f"steps at {_shown(ident.values_of(x))}"
                + ("" if smooth["ok"] else " (not smooth there)")
            )
        stages["starts"] += [
            {
                "steps": int(steps[count - 1]),
                "values": ident.values_of(r["x"]),
                "loss": r["loss"],
                "message": r["result"].message,
                "restarts": r["restarts"],
                "smooth": r["smooth"]["ok"],
            }
            for r in runs
        ]
        accepted = min(runs, key=lambda r: r["loss"])
        if accepted["smooth"]["ok"]:
            break
    first = accepted["count"]
    history = list(accepted["result"].loss_history)
    grad_norms = list(accepted["result"].grad_norm_history)
    stages["continuation"] = [_stage_record(ident, accepted, steps)]
    taken = [accepted]
    if accepted["smooth"]["ok"]:
        for count in [c for c in counts if c > first]:
            # From the basin carried on, and from the design's best point on this horizon:
            # a parameter the shorter horizon hardly saw may have been left far off, where a
            # local fit sees it too weakly to move it (an effect ∝ its value, in log space).
            origins = [("continued", accepted["x"])]
            if points > 0:
                best_here = xs[int(np.argmin(profiles[:, :count].mean(axis=1)))]
                origins.append(("design", best_here))
            tried = []
            for origin, start in origins:
                y, result, smooth, restarts = _settled(ident, start, count, max_iterations)
                tried.append(
                    {
                        "count": count,
                        "x": y,
                        "result": result,
                        "smooth": smooth,
                        "restarts": restarts,
                        "from": origin,
                        "loss": smooth["loss"],
                    }
                )
            good = [t for t in tried if t["smooth"]["ok"]]
            stage = min(good or tried, key=lambda t: t["loss"])
            result, y = stage["result"], stage["x"]
            stage["earlier"] = earlier_fit(ident, accepted, y)
            stages["continuation"].append(_stage_record(ident, stage, steps))
            why = (
                "rough" if not stage["smooth"]["ok"]
                else "worse on the earlier horizon" if not stage["earlier"]["ok"]
                else ""
            )  # fmt: skip
            say(
                f"horizon {steps[count - 1]} steps: loss {stage['loss']:.4g} at "
                f"{_shown(ident.values_of(y))}" + (f" ({why}: not taken)" if why else "")
            )
            if why:
                break
            history += result.loss_history
            grad_norms += result.grad_norm_history
            accepted = stage
            taken.append(stage)
    count, x = accepted["count"], accepted["x"]
    checks, errors = _checks(ident, x, accepted["loss"], count, accepted["smooth"])
    checks["stages_agree"] = stage_agreement(ident, taken, steps)
    message = accepted["result"].message
    checks["converged"] = {"ok": not message.startswith("stopped"), "message": message}
    if not checks["converged"]["ok"]:
        checks["converged"]["why"] = message
    failed = [c["why"] for c in checks.values() if not c["ok"] and "why" in c]
    target = ident.target
    stages["fitted_steps"] = int(steps[count - 1])
    stages["loss_history"], stages["grad_norm_history"] = history, grad_norms
    return Result(
        values=ident.values_of(x),
        params=ident.params_of(x),
        loss=accepted["loss"],
        rms=float(math.sqrt(max(accepted["loss"], 0.0)) * target.scale),
        standard_errors=errors,
        success=not failed,
        reason="; ".join(failed),
        stages=stages,
        checks=checks,
        evaluations=ident.evaluations - evaluations,
        seconds=clock.perf_counter() - t0,
    )


def stage_agreement(
    ident: Identification, taken: list, steps, limit: float = 2.0, close: float = 1e-3
) -> dict:
    """Do the continuation stages that were taken agree within their standard errors? Each
    earlier stage's values against the last one's, parameter by parameter (log space for
    positive ones): |Δ| over √(se_a² + se_b²), each stage's Gauss–Newton errors on its own
    horizon. A fit whose stages part by more than `limit` of those has changed its answer
    with the horizon, and its last answer is not to be trusted on its own errors. Values
    within `close` (0.1 % of a positive value) agree whatever their errors: a noiseless
    observation fitted to the rounding's floor has errors of 10⁻⁵ and below, which measure
    the rounding, not the answer."""
    if len(taken) < 2:
        return {"ok": True, "z": {}}
    names = _flat_names(ident)

    def errors(stage):
        r, jac = (np.asarray(a) for a in ident.jacobian(stage["x"], stage["count"]))
        return _standard_errors(jac, r, _noise_in_residuals(getattr(ident, "target", None)))

    last = taken[-1]
    last_se = errors(last)
    z, parted = {}, []
    for stage in taken[:-1]:
        se = errors(stage)
        delta = np.abs(np.asarray(last["x"], float) - np.asarray(stage["x"], float))
        with np.errstate(invalid="ignore", divide="ignore"):
            score = np.where(delta > 0, delta / np.hypot(se, last_se), 0.0)
        label = f"{int(steps[stage['count'] - 1])} steps"
        z[label] = dict(zip(names, np.nan_to_num(score, posinf=inf).tolist()))
        parted += [
            f"{n} {score[j]:.1f} standard errors apart at {label}"
            for j, n in enumerate(names)
            if score[j] > limit
            and delta[j] > close * (1.0 if _positive(ident, j) else max(abs(last["x"][j]), 1e-12))
        ]
    out = {"ok": not parted, "z": z, "against": f"{int(steps[last['count'] - 1])} steps"}
    if parted:
        out["why"] = "the horizon stages disagree: " + "; ".join(parted)
    return out


def earlier_fit(ident: Identification, accepted: dict, y) -> dict:
    """Does a longer stage's result `y` fit the accepted stage's horizon as well as the
    accepted values do, within that horizon's noise? A continuation may only add what the
    longer horizon sees, not trade away what the shorter one had fitted.

    The accepted loss L over M residuals is its noise where the observation's noise is not
    known (or the noise's own (σ/scale)² where it is, if larger): a mean of M squared
    residuals at the noise level has a relative spread √(2/M), so `y` may add at most three
    of those, plus the rounding's floor (`loss_floor`)."""
    count = accepted["count"]
    before = float(accepted["loss"])
    after = float(ident.batch_losses(np.asarray([y], float), count)[0])
    residuals = _residual_count(ident.target, count)
    level = before
    if ident.target.noise:
        level = max(level, (ident.target.noise / ident.target.scale) ** 2)
    allowed = before + 3 * level * math.sqrt(2 / residuals) + ident.loss_floor(before, count)
    return {"ok": bool(after <= allowed), "loss": after, "allowed": allowed, "count": count}


def _stage_record(ident, stage, steps) -> dict:
    return {
        "steps": int(steps[stage["count"] - 1]),
        "values": ident.values_of(stage["x"]),
        "loss": stage["loss"],
        "iterations": len(stage["result"].loss_history),
        "message": stage["result"].message,
        "restarts": stage["restarts"],
        "from": stage.get("from", "design"),
        "smooth": stage["smooth"],
        **({"earlier_horizon": stage["earlier"]} if "earlier" in stage else {}),
    }


def _shown(values: dict) -> str:
    return ", ".join(f"{k}={np.round(v, 6).tolist()}" for k, v in values.items())


# A fit's RMS residual may be this many times the observation's known noise.
RESIDUAL_NOISES = 2.0


def smoothness(ident: Identification, x, counts, relative: float = 0.1) -> dict:
    """Is the loss smooth around `x`, for each prefix count in `counts`? -> {count: verdict}.

    Probes at −2δ, −δ, +δ, +2δ along each parameter (δ: 10 % of the value, well above
    float32's noise): a smooth loss is close to the parabola through the five values
    (within a fifth of their range); on a rough, chaotic horizon small changes decorrelate
    the flow and the five values scatter. Also a local minimum: neither ±δ is lower.

    A sharp well passes too: where the centre's loss is what the observation's known noise
    alone leaves (`_at_the_noise`) and every probe, finite, lies a quarter or more above
    it. Past the horizon where small changes decorrelate the flow, the loss around the
    answer is a dip narrower than δ, which no parabola follows; a dip elsewhere in a rough
    landscape has residuals above the noise. One vmapped batch serves every count.
    """
    x = np.asarray(x, float)
    probes = []
    offsets = np.array([-2.0, -1.0, 1.0, 2.0])
    for j in range(len(x)):
        d = math.log1p(relative) if _positive(ident, j) else relative * max(abs(x[j]), 0.1)
        for k in offsets:
            y = x.copy()
            y[j] += k * d
            probes.append(y)
    profiles = ident.batch_profiles(np.array([x, *probes]))
    t = np.array([0.0, *offsets])
    basis = np.stack([np.ones_like(t), t, t**2], 1)
    out = {}
    for count in counts:
        losses = profiles[:, :count].mean(axis=1)
        floor = ident.loss_floor(losses[0], count)
        at_noise = _at_the_noise(ident, losses[0], count)
        misfits, flat, wells, lower = [], [], [], False
        for j in range(len(x)):
            v = np.array([losses[0], *losses[1 + 4 * j : 5 + 4 * j]])
            spread = float(np.ptp(v))
            fit = basis @ np.linalg.lstsq(basis, v, rcond=None)[0]
            misfits.append(float(np.max(np.abs(v - fit)) / spread) if spread > 0 else 0.0)
            # A loss that moves no more than the rounding does: this horizon does not see
            # the parameter (yet); it does not make the landscape rough.
            flat.append(bool(spread <= floor))
            finite = bool(np.all(np.isfinite(v)))  # an overflowed probe reads +inf
            wells.append(bool(at_noise and finite and np.min(v[1:]) > 1.25 * v[0] + floor))
            lower |= bool(min(v[2], v[3]) < v[0] * (1 - 1e-3) - floor)
        # Smooth: every parameter the horizon sees lies on its parabola or in a sharp well
        # at the noise, and it sees one.
        ok = not all(flat) and all(m <= 0.2 or f or w for m, f, w in zip(misfits, flat, wells))
        out[count] = {
            "ok": ok,
            "local_minimum": not lower,
            "parabola_misfit": misfits,
            "flat": flat,
            "well": wells,
            "loss": float(losses[0]),
        }
        lowest = int(np.argmin(losses))
        if lowest > 0 and losses[lowest] < losses[0] * (1 - 1e-3) - floor:
            out[count]["lower"] = probes[lowest - 1]  # where a restart goes; not reported
    return out


def _residual_count(target, count: int) -> int:
    """M: the residuals over the first `count` observation times (values a time × times)."""
    values = getattr(target, "values", None)
    per_time = 1 if values is None else max(1, int(np.prod(np.shape(values)[1:])))
    return count * per_time


def _at_the_noise(ident: Identification, loss: float, count: int) -> bool:
    """Whether a loss over `count` times is what the observation's known noise alone leaves:
    its mean square residual within three of its own standard deviations (σ²√(2/M) over M
    residuals) of σ². False where the noise is not known."""
    target = getattr(ident, "target", None)
    noise = getattr(target, "noise", None)
    if not noise:
        return False
    residuals = _residual_count(target, count)
    level = (noise / target.scale) ** 2
    return bool(loss <= level * (1 + 3 * math.sqrt(2 / residuals)))


def _settled(ident: Identification, x, count: int, max_iterations: int, restarts: int = 3):
    """A local fit on `count` times that ends at a local minimum where the landscape is
    smooth: where L-BFGS-B stops with a probe 10–20 % away lower (a stall on a badly
    scaled or weakly seen parameter), it restarts from that probe, up to `restarts` times.
    Returns (x, FitResult, smoothness verdict, restarts made)."""
    made, history, grad_norms = 0, [], []
    while True:
        x, result = ident.local_fit(x, count, max_iterations)
        history += result.loss_history
        grad_norms += result.grad_norm_history
        verdict = smoothness(ident, x, [count])[count]
        lower = verdict.pop("lower", None)
        if lower is None or not verdict["ok"] or made == restarts:
            result.loss_history, result.grad_norm_history = history, grad_norms
            return x, result, verdict, made
        x, made = lower, made + 1


def _checks(ident: Identification, x, loss: float, count: int, smooth: dict):
    """Residual, landscape, sensitivity and growth checks at `x`; and the standard errors."""
    target = ident.target
    r, jac = ident.jacobian(x, count)
    m, p = jac.shape
    rms = math.sqrt(float(np.mean(r**2))) * target.scale
    steps = int(target.steps[count - 1])
    checks = {}
    # The residual: at the noise where it is known, else a tenth of the observation's spread.
    limit, against = (
        (RESIDUAL_NOISES * target.noise, f"twice the noise {target.noise:.3g}")
        if target.noise
        else (0.1 * target.scale, f"a tenth of the observation's spread {target.scale:.3g}")
    )
    # Forward mode through the rollout (the pure-JAX JVP) can fail where reverse mode does
    # not (a derivative of a coincident pair's distance): then nothing is known of the
    # errors.
    finite = bool(np.all(np.isfinite(jac)) and np.all(np.isfinite(r)))
    checks["jacobian"] = {
        "ok": finite,
        "why": f"the residuals' Jacobian over {steps} steps is not finite: no standard errors",
    }
    if not finite:  # the diagnostics below read what is finite of it
        jac = np.where(np.isfinite(jac), jac, 0.0)
    checks["residual"] = {
        "ok": rms <= limit,
        "rms": rms,
        "units": target.units,
        "why": f"stalled: residual {rms:.3g} {target.units} RMS over {steps} steps, above "
        + against,
    }
    checks["landscape"] = {
        **smooth,
        "ok": bool(smooth["ok"] and smooth["local_minimum"]),
        "why": f"rough landscape over {steps} steps: "
        + "; ".join(
            ([] if smooth["local_minimum"] else ["a value 10 % away has a lower loss"])
            + (
                []
                if smooth["ok"]
                else ["the loss does not move at the 10 % scale"]
                if all(smooth.get("flat", [False]))
                else ["the loss is not smooth at the 10 % scale"]
            )
        ),
    }
    # Gauss–Newton standard errors, in log space for positive fields (relative errors), with
    # σ² the residual's variance over M − p degrees of freedom or the known noise's, the
    # larger (`_standard_errors` says why).
    names = _flat_names(ident)
    gram = jac.T @ jac
    se = _standard_errors(jac, r, _noise_in_residuals(target)) if finite else np.full(p, inf)
    # One parameter: also the spread of refits to noise drawn about the fitted prediction
    # (`bootstrap_spread`), which sees how the observation bends over the errors' range;
    # the error is the larger of the two.
    boot = _bootstrap(ident, x, r, count, se) if finite and p == 1 else None
    if boot is not None:
        boot["gauss_newton"] = float(se[0])  # both in log space for a positive field
        se = np.maximum(se, boot["spread"])
    errors, relative = {}, {}
    for j, name in enumerate(names):
        if _positive(ident, j):
            value = float(np.exp(x[j]))
            errors[name] = {"value": value, "standard_error": value * se[j], "relative": se[j]}
            relative[name] = float(se[j])
        else:
            errors[name] = {"value": float(x[j]), "standard_error": float(se[j])}
            relative[name] = float(se[j] / max(abs(x[j]), 1e-12))
        if boot is not None:
            errors[name]["bootstrap"] = boot
    # Identifiable: each value known to 10 % (one standard error) from this observation.
    # Also reported: how much a 10 % change moves the observation (RMS, in its spread).
    sensitivity = np.linalg.norm(jac, axis=0) * np.log(1.1) / math.sqrt(m)
    norm = np.sqrt(np.maximum(np.diag(gram), 1e-300))
    weak = [n for n in names if not relative[n] <= 0.1]
    checks["identifiable"] = {
        "ok": not weak,
        "relative_standard_errors": relative,
        "sensitivity_per_10_percent": dict(zip(names, sensitivity.tolist())),
        "condition": float(np.linalg.cond(gram / np.outer(norm, norm))) if p > 1 else 1.0,
        "why": "not identifiable from this observation: "
        + ", ".join(f"{n} ±{relative[n]:.0%}" for n in weak)
        + " (one standard error)",
    }
    # Inside the box: a value on a bound is where the box stopped the fit, not a minimum.
    margin = 1e-6 * (ident.high - ident.low)
    on_bound = [
        f"{n} at the box's {'lower' if x[j] <= ident.low[j] + margin[j] else 'upper'} bound"
        for j, n in enumerate(names)
        if x[j] <= ident.low[j] + margin[j] or x[j] >= ident.high[j] - margin[j]
    ]
    checks["inside_bounds"] = {
        "ok": not on_bound,
        "why": "stopped by the box: " + ", ".join(on_bound) + " (widen --bounds, or fix it)",
    }
    # How fast the observation's sensitivity grows along the fitted times (chaos shows as
    # exponential growth; a smooth flow grows it like a power of time).
    # Per time: the RMS change of the observation (in its spread) that a 10 % change of
    # the largest-moving parameter makes, to first order.
    by_time = jac.reshape(count, -1, p)
    per_time = np.max(np.linalg.norm(by_time, axis=1), axis=1) * np.log(1.1)
    per_time /= math.sqrt(by_time.shape[1])
    rates = growth(np.asarray(target.steps[:count]), per_time)
    checks["horizon"] = {
        "ok": True,
        "fitted_steps": steps,
        "all_steps": int(target.steps[-1]),
        "sensitivity_by_time": per_time.tolist(),
        **rates,
        **predictable(steps, per_time[-1], rates.get("growth_per_step")),
    }
    for check in checks.values():  # a reason only where a check fails
        if check["ok"]:
            check.pop("why", None)
    return checks, errors


def _standard_errors(jac, r, noise: float | None = None) -> np.ndarray:
    """Gauss–Newton standard errors, sqrt(diag(σ² (JᵀJ)⁻¹)) with σ² = |r|²/(M − p), or the
    known noise's σ² (`noise`, in the residuals' units) where that is larger; infinite for a
    parameter the observed values do not determine: M ≤ p (as many unknowns as values), or a
    direction of parameters that leaves them unchanged (J rank-deficient), where a
    pseudo-inverse would report an error as small as the residual; all infinite where J or r
    is not finite.

    Why the larger: an error is set by the noise on the values that move with the
    parameters (J's rows), partly covered pixels and wet columns, which carry the whole
    noise. The residual's variance averages in the values the noise was clipped on (dry and
    full pixels, dry columns), whose rows of J are zero: on an occupancy observation half of
    whose pixels are clipped it reads the noise 0.7 times its size."""
    m, p = jac.shape
    if m <= p or not (np.all(np.isfinite(jac)) and np.all(np.isfinite(r))):
        return np.full(p, inf)
    sigma2 = max(float(np.sum(r**2) / (m - p)), float(noise or 0.0) ** 2)
    scale = np.linalg.norm(jac, axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    _, sv, vt = np.linalg.svd(jac / scale, full_matrices=False)
    null = sv <= 1e-6 * sv.max() if sv.max() > 0 else np.ones_like(sv, bool)
    inverse = np.where(null, inf, 1.0 / np.maximum(sv, 1e-300) ** 2)
    # Parameter j's variance: Σ_k V_jk² / s_k²; any null direction it takes part in is ∞.
    weights = vt.T**2
    with np.errstate(invalid="ignore"):  # 0 · ∞ where a parameter is outside a null direction
        variance = np.where(weights > 1e-12, weights * inverse, 0.0).sum(axis=1)
    return np.sqrt(sigma2 * variance) / scale


def bootstrap_spread(
    predictions, offsets, fitted: int, sigma: float, clip=None, draws: int = 400, seed: int = 0
) -> dict:
    """The spread of one parameter refitted to synthetic observations, each the fitted
    prediction plus normal noise of `sigma`, clipped to `clip` (low, high) as the
    observation's values are, refitted by least squares over a grid of the parameter.
    `predictions` [G, M] are the model's values at the grid's points, `offsets` [G] the
    points' offsets from the fit (evenly spaced), `fitted` the grid's index of the fit.

    A parametric bootstrap (Efron & Tibshirani 1993, ch. 6) over a grid: where the
    observation bends over the range the errors span (a side on which the loss is flat,
    pixels that fill up or empty), refits scatter further than the Gauss–Newton error of
    the linear model says. Returns the refits' standard deviation (`spread`), their mean
    offset from the fit (`shift`) and the fraction that ended on the grid's edge
    (`at_edge`: the spread is then a lower bound)."""
    predictions = np.asarray(predictions, float)
    offsets = np.asarray(offsets, float)
    rng = np.random.default_rng(seed)
    synthetic = predictions[fitted] + rng.normal(0.0, sigma, (draws, predictions.shape[1]))
    if clip is not None:
        synthetic = np.clip(synthetic, *clip)
    refit, inner = refit_on_grid(predictions, offsets, synthetic)
    return {
        "spread": float(np.std(refit, ddof=1)),
        "shift": float(np.mean(refit)),
        "at_edge": float(np.mean(~inner)),
        "draws": draws,
    }


def refit_on_grid(predictions, offsets, observations):
    """Least-squares refits of one parameter over a grid: for each row of `observations`
    [B, M], the offset (of `offsets` [G], evenly spaced) whose prediction (`predictions`
    [G, M]) is nearest, refined by the parabola through it and its neighbours. Returns the
    refits [B] and whether each fell inside the grid's edges [B]."""
    # Each refit's loss over the grid, |p_g − y_b|², less the |y_b|² all points share.
    loss = np.sum(predictions**2, axis=1)[:, None] - 2 * predictions @ observations.T
    best = np.argmin(loss, axis=0)
    refit = offsets[best].copy()
    inner = (best > 0) & (best < len(offsets) - 1)
    k, cols = best[inner], np.nonzero(inner)[0]
    a, b, c = loss[k - 1, cols], loss[k, cols], loss[k + 1, cols]
    curve = a - 2 * b + c
    with np.errstate(invalid="ignore", divide="ignore"):  # the parabola's vertex
        vertex = np.where(curve > 0, 0.5 * (a - c) / curve, 0.0)
    refit[inner] += np.clip(vertex, -0.5, 0.5) * (offsets[1] - offsets[0])
    return refit, inner


def _bootstrap(ident: Identification, x, r, count: int, se) -> dict | None:
    """`bootstrap_spread` of a one-parameter fit at `x` (log space for a positive field):
    a grid of 33 points over ±8 Gauss–Newton errors (at least ±0.02), cut at the box, twice
    as wide (up to ±1) while more than 1 % of the refits end on its edge; the noise the known
    one or the residual's, the larger (`_standard_errors`). None where no grid is laid: an
    error beyond ±1/8 (the value is not identifiable to 10 % anyway), a zero noise, a
    rollout that is not finite."""
    target = ident.target
    sigma = bootstrap_noise(target, r)
    if not np.isfinite(se[0]) or sigma == 0.0:
        return None
    clip = {"occupancy": (0.0, 1.0), "height": (0.0, inf)}.get(target.kind)
    base = max(8 * float(se[0]), 0.02) / 16
    rows = {}  # residuals by offset in steps of `base`: a wider grid reuses every other point
    scale, out = 1, None
    while scale * base <= 1 / 16 and (out is None or out["at_edge"] > 0.01):
        steps = [scale * k for k in range(-16, 17)]
        offsets, predictions = grid_predictions(ident, x, count, base, steps, rows)
        if len(offsets) < 3 or not np.all(np.isfinite(predictions)):
            return out
        fitted = int(np.argmin(np.abs(offsets)))
        out = bootstrap_spread(predictions, offsets, fitted, sigma, clip)
        out["width"] = 16 * scale * base
        scale *= 2
    return out


def bootstrap_noise(target, r) -> float:
    """The noise of a bootstrap's synthetic observations, in the observation's units: the
    known one or the residual's `r` (over the values' scale), the larger
    (`_standard_errors`)."""
    sigma2 = max(float(np.sum(r**2) / max(r.size - 1, 1)), (_noise_in_residuals(target) or 0) ** 2)
    return math.sqrt(sigma2) * target.scale


def grid_predictions(ident: Identification, x, count: int, step: float, keys, rows=None):
    """(offsets [G], predictions [G, M]) of a one-parameter fit on the grid x + k·step for
    k in `keys` (those inside the box), over the first `count` observation times. `rows`, a
    dict by k, keeps the residuals already computed."""
    rows = {} if rows is None else rows
    keys = [k for k in keys if ident.low[0] <= x[0] + k * step <= ident.high[0]]
    for k in keys:
        if k not in rows:
            rows[k] = ident.jacobian(np.array([x[0] + k * step]), count)[0]
    observed = np.asarray(ident.target.values[:count], float).ravel()
    residuals = np.asarray([rows[k] for k in keys] or np.zeros((0, observed.size)))
    return step * np.array(keys, float), observed + residuals * ident.target.scale


def _noise_in_residuals(target) -> float | None:
    """The observation's known noise in the residuals' units (over the values' scale)."""
    noise = getattr(target, "noise", None)
    return noise / target.scale if noise else None


def predictable(steps: int, sensitivity: float, rate: float | None) -> dict:
    """The step at which a 10 % change of a parameter moves the observation, to first
    order, by its whole spread, extrapolated at the fitted growth rate: past it a fit's
    landscape turns nonlinear at the 10 % scale (in a chaotic flow, rough)."""
    if not rate or rate <= 0 or not sensitivity > 0:
        return {"predictable_steps": None}
    ahead = math.log(1.0 / sensitivity) / rate
    return {"predictable_steps": int(round(steps + ahead)), "past_predictable": bool(ahead < 0)}


def growth(steps, sensitivity) -> dict:
    """log |∂ observation_k / ∂θ| ≈ a + λ·step fitted over the later half of the times."""
    keep = (sensitivity > 0) & np.isfinite(sensitivity)
    steps, sensitivity = steps[keep], sensitivity[keep]
    if len(steps) < 4:
        return {}
    half = steps >= np.median(steps)
    rate = float(np.polyfit(steps[half], np.log(sensitivity[half]), 1)[0])
    return {"growth_per_step": rate, "steps_to_grow_e": float(1 / rate) if rate > 0 else None}


def _flat_names(ident: Identification) -> list[str]:
    out = []
    for name, shape in zip(ident.names, ident.shapes):
        size = int(np.prod(shape)) if shape else 1
        out += [name] if size == 1 else [f"{name}[{i}]" for i in range(size)]
    return out


def _positive(ident: Identification, j: int) -> bool:
    i = 0
    for name, shape in zip(ident.names, ident.shapes):
        size = int(np.prod(shape)) if shape else 1
        if j < i + size:
            return name not in local.SIGNED
        i += size
    return False


# ----------------------------------------------------------------------------- jpbf fit


def trajectory_target(traj, built) -> Target:
    """A positions `Target` for a jpbf trajectory made from the same scene: the fluid
    particles' positions at every saved frame, scale the spacing."""
    static = np.asarray(traj.static)
    local.check_same_particles(built, static, traj.path)
    fluid = jnp.asarray(np.flatnonzero(~static))
    steps = np.asarray(traj.series("step"), int)
    values = np.asarray(traj.series("position"), float)[:, np.asarray(fluid)]
    return Target(
        lambda position, _: position[fluid],
        steps,
        values,
        float(built.config.spacing),
        "positions",
        UNITS["positions"],
    )


def prepare(
    target_path, scene, keys, loss=None, bounds=None, precision=None, noise=None, steps=None
) -> tuple[Identification, dict]:
    """The `Identification` behind `jpbf fit`, and a description of its target for FIT.json.

    `target_path` is an observation file (its kind told by the file) or a jpbf trajectory;
    a trajectory is fitted by its positions (`loss` "positions", the default) or measured as
    an observation of kind `loss` first. `bounds` maps scene keys to (low, high); `noise`
    the observation noise's standard deviation, where known; `steps` fits the times up to
    that step only.
    """
    from jpbf import scene as scene_mod
    from jpbf.inverse import observe
    from jpbf.io import Trajectory
    from jpbf.simulate.rollout import simulator_for

    local.check_keys(scene, keys)
    kind = observe.file_kind(target_path)
    if kind != "trajectory" and loss not in (None, kind):
        raise ObservationError(
            f"'{target_path}' is a {kind} observation: --loss applies to trajectories only"
        )
    built = scene_mod.build(scene, dtype=precision)
    sim = simulator_for(built.config)
    dt = float(built.params.dt)
    if kind == "trajectory":
        with Trajectory(target_path) as traj:
            if loss in (None, "positions"):
                target = trajectory_target(traj, built)
            else:
                target = observation_target(observe.measure(traj, loss), built.config, dt)
    else:
        target = observation_target(observe.read(target_path), built.config, dt)
    if noise is not None:
        target = dataclasses.replace(target, noise=float(noise))
    if steps is not None:
        count = int(np.searchsorted(target.steps, steps, side="right"))
        if count < 2:
            raise ObservationError(f"--steps {steps} leaves fewer than two observation times")
        target = target.prefix(count)
    names = [local.SCENE_KEYS[k] for k in keys]
    box = {}
    for key, name in zip(keys, names):
        low, high = (bounds or {}).get(key) or default_bounds(key, getattr(built.params, name))
        if not low < high or (name not in local.SIGNED and low <= 0):
            raise SceneError(f"--bounds {key}={low},{high}: need 0 < low < high")
        low, high = local.within_limits(name, low, high)  # the design samples this box too
        start = np.atleast_1d(np.asarray(getattr(built.params, name), float))
        if np.any(start < low) or np.any(start > high):
            raise SceneError(
                f"{key} starts at {start.tolist()}, outside its box [{low:g}, {high:g}]; "
                "give --bounds or another start"
            )
        box[name] = (float(low), float(high))
    ident = Identification(sim, built.state, built.params, target, names, box)
    described = {
        "target": str(target_path),
        "kind": target.kind,
        "units": target.units,
        "scale": target.scale,
        "times": int(len(target.steps)),
        "steps": int(target.steps[-1]),
        "noise": target.noise,
        "time_rounding_s": target.rounding,
        "precision": built.config.dtype,
        "bounds": {k: box[n] for k, n in zip(keys, names)},
    }
    return ident, described
