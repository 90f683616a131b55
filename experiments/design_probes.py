"""Three variations of the truncated ascent on the 2D pour, against CMA-ES in the same run:
what was tried to close the gap between them, and what it gave.

    python experiments/design_probes.py [--seconds 20] [--seeds 5] [--small]
    python experiments/design_probes.py --critics   # both critics along the scene's design

- `random_start`: random search for the first quarter of the budget, then the truncated
  ascent from the best design it found (a seed now moves the ascent's start);
- `cma_polish`: CMA-ES for the first 60 % of the budget, then the truncated ascent from its
  best design (does the gradient add to what CMA-ES found?);
- `clear_flight`: the truncated ascent with a critic that knows the walls: a particle's
  landing counts only where its free flight passes no static particle closer than half a
  spacing (its path sampled at 48 points against a distance field of the static particles
  on a grid of one spacing; the closest point of the path, through one logistic step a
  quarter spacing wide). The plain critic credits wine that moves toward the glass
  inside the bottle, as if the bottle's wall were not there.

Each run's best design is assessed over 16 starts whose fluid is moved by 1e-4 spacings,
as in `experiments/design.py`. Writes results/design_probes.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from design import pour_problem
from provenance import provenance

from jpbf.inverse import design
from jpbf.physics import bodies, events

RESULTS = Path(__file__).parent / "results"
PATH_POINTS = 48


@dataclasses.dataclass(frozen=True)
class ClearFlight(design.Inside):
    """`Inside`, whose critic counts a landing only along a flight clear of the walls."""

    static: np.ndarray | None = None  # [S] indices of the static particles
    cells: np.ndarray | None = None  # [C, dim] grid nodes, one spacing apart
    shape: tuple = ()
    origin: tuple = ()

    def critic(self, state, spacing, remaining, gravity, fall=None):
        inside, lands, flight = self.landing(state, spacing, remaining, gravity, fall)
        x, v = state.position, state.velocity
        a = jnp.asarray(gravity, x.dtype)
        fractions = jnp.arange(1, PATH_POINTS + 1, dtype=x.dtype) / PATH_POINTS
        tau = (flight[:, None] * fractions)[..., None]  # [N, P, 1]
        path = x[:, None, :] + v[:, None, :] * tau + 0.5 * a * tau**2
        walls = jax.lax.stop_gradient(x[jnp.asarray(self.static)])
        cells = jnp.asarray(self.cells, x.dtype)
        field = jnp.sqrt(jnp.min(jnp.sum((cells[:, None] - walls[None]) ** 2, -1), 1))
        # The project's grid read (trilinear in 3D, bilinear here), on a field of this state.
        grid = bodies.SampledField(self.origin, spacing, field.reshape(self.shape), digest="")
        clearance, _ = bodies.sample_field(grid, path.reshape(-1, 2), gradient=False)
        clearance = clearance.reshape(path.shape[:2])
        closest = jnp.min(clearance, axis=1)
        clear = jax.nn.sigmoid((closest - 0.5 * spacing) / (0.25 * spacing))
        return self._share(inside + (1.0 - inside) * lands * clear)


def clear_flight_problem(problem: design.Problem) -> design.Problem:
    """The same pour, its objective's critic aware of the static particles."""
    config, glass = problem.built.config, problem.objective
    lo, hi, s = np.asarray(config.domain_min), np.asarray(config.domain_max), config.spacing
    shape = tuple(int(n) for n in np.floor((hi - lo) / s + 1e-9).astype(int) + 1)
    axes = [lo[d] + s * np.arange(shape[d]) for d in range(2)]
    cells = np.stack([c.ravel() for c in np.meshgrid(*axes, indexing="ij")], 1)
    static = np.flatnonzero(np.asarray(problem.built.state.static))
    objective = ClearFlight(glass.group, glass.lo, glass.hi, static=static, cells=cells,
                            shape=shape, origin=tuple(lo))  # fmt: skip
    return design.Problem(problem.built, problem.variables, objective, problem.steps)


def staged(problem, evaluators, first, fraction, seconds, seed):
    """`first` ("random" or "cma") for `fraction` of the budget, then the truncated ascent
    from its best design for the rest: (the best design of either, its value, rollouts of
    each, the first stage's best)."""
    h1 = design.optimise(problem, first, fraction * seconds, seed=seed, evaluators=evaluators)
    h2 = design.optimise(problem, "truncated", (1 - fraction) * seconds, seed=seed,
                         evaluators=evaluators, start=h1.best_design)  # fmt: skip
    best = h2.best_design if h2.best[-1] > h1.best[-1] else h1.best_design
    return best, max(h1.best[-1], h2.best[-1]), (len(h1.value), len(h2.value)), h1.best[-1]


def critic_reads(problem: design.Problem, walled: design.Problem) -> list[dict]:
    """Along the scene's design, at each window's end (20 steps): the plain critic's read,
    the wall-aware one's, and the share inside the glass now."""
    params = problem.params(jnp.asarray(problem.start, problem.built.state.position.dtype))
    state, lists = problem.built.state, problem.neighbors
    config, fall = problem.built.config, problem.fall()
    rows = []
    for k in range(problem.steps // 20):
        state, lists = problem.sim.rollout(params, state, lists, 20)
        remaining = (problem.steps - 20 * (k + 1)) * params.dt
        gravity = events.gravity(params, state, config)
        spacing = config.spacing

        def read(p):
            return float(p.objective.critic(state, spacing, remaining, gravity, fall))

        inside, _, _ = problem.objective.landing(state, spacing, remaining, gravity, fall)
        share = float(problem.objective._share(inside))
        time_s = round(20 * (k + 1) * float(params.dt), 4)
        rows.append(dict(t=time_s, plain=read(problem), walls=read(walled), inside=share))
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--small", action="store_true", help="a smoke run")
    parser.add_argument("--out", default=str(RESULTS / "design_probes.json"))
    parser.add_argument(
        "--critics", action="store_true",
        help="only both critics at each window's end along the scene's design "
        "(results/design_probes_critics.json)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    problem = pour_problem(args.small)
    walled = clear_flight_problem(problem)
    if args.critics:
        command = "python experiments/design_probes.py --critics"
        rows = critic_reads(problem, walled)
        for row in rows:
            print(f"t {row['t']:.2f} s: plain {row['plain']:.3f}, knowing the walls "
                  f"{row['walls']:.3f}, inside {row['inside']:.3f}")  # fmt: skip
        out = RESULTS / "design_probes_critics.json"
        out.write_text(json.dumps(dict(command=command, provenance=provenance(command),
                                       windows=rows), indent=1) + "\n")  # fmt: skip
        print(f"wrote {out}")
        return 0
    plain, clear = design.Evaluators(problem), design.Evaluators(walled)
    u0 = np.asarray(problem.start, float)
    plain.values(np.repeat(u0[None], 4, axis=0))
    for evaluators in (plain, clear):
        evaluators.gradients(u0[None], truncated=True)
    runs = {name: [] for name in ("cma", "random_start", "cma_polish", "clear_flight")}
    for seed in range(args.seeds):
        for name in runs:
            first_best = None  # the staged methods' first stage's best
            if name == "cma":
                h = design.optimise(problem, "cma", args.seconds, seed=seed, evaluators=plain)
                best, value, counts = h.best_design, h.best[-1], (len(h.value),)
            elif name == "clear_flight":
                h = design.optimise(walled, "truncated", args.seconds, seed=seed, evaluators=clear)
                best, value, counts = h.best_design, h.best[-1], (len(h.value),)
            else:
                first, fraction = ("random", 0.25) if name == "random_start" else ("cma", 0.6)
                best, value, counts, first_best = staged(
                    problem, plain, first, fraction, args.seconds, seed
                )
            assessed = plain.assess(best).as_dict()
            runs[name].append(
                dict(
                    seed=seed,
                    best=float(value),
                    first_stage_best=first_best,
                    rollouts=counts,
                    assessed=assessed,
                    design=np.asarray(best).tolist(),
                )  # fmt: skip
            )
            staged_from = "" if first_best is None else f" (first stage {first_best:.4f})"
            print(f"{name:13s} seed {seed}: best {value:.4f}{staged_from}, rollouts {counts}, "
                  f"assessed {assessed['mean']:.4f}", flush=True)  # fmt: skip
    summary = {
        name: dict(
            median_assessed=float(np.median([r["assessed"]["mean"] for r in rs])),
            assessed=[r["assessed"]["mean"] for r in rs],
            median_best=float(np.median([r["best"] for r in rs])),
        )
        for name, rs in runs.items()
    }
    for name, s in summary.items():
        print(f"{name:13s} median assessed {s['median_assessed']:.4f} "
              f"(best single {s['median_best']:.4f})")  # fmt: skip
    command = " ".join(
        ["python experiments/design_probes.py", *(sys.argv[1:] if argv is None else argv)]
    )
    result = dict(
        command=command,
        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        hardware=f"{platform.machine()} CPU, {os.cpu_count()} cores",
        provenance=provenance(command),
        seconds=args.seconds,
        summary=summary,
        runs=runs,
    )
    Path(args.out).write_text(json.dumps(result, indent=1, default=float) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
