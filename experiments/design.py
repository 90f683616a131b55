"""Design optimisation at equal wall time: the gradient estimators of `jpbf.inverse.design`
against random search and CMA-ES, every method from several seeds on three problems of 12
or more design variables.

    python experiments/design.py [--problems steer,pour,slosh] [--seconds 60] [--seeds 5]
                                 [--methods mixed,mixed_clipped,smoothed,clipped,random,cma]
    python experiments/design.py --problems steer --variance 64   # the estimators' variances
    python experiments/design.py --directions 16   # does the gradient point uphill?

Problems (scenes written here, small enough for a 2-core CPU):

- steer: a 2D blob of water (0.1 × 0.1 m, spacing 1 cm, 100 particles) in a 0.6 × 0.3 m
  box, pushed by the x component of 12 gravity keys (0.05 s apart, ±6 m/s²) into a band
  0.35–0.5 m from the left wall at 0.6 s (the band is mid-box: it must be pushed and braked).
- pour: `experiments/scenes/pour_2d.toml` (1.2 s, 240 steps of 2 substeps), its bottle turned
  by 12 keys 0.1 s apart, key k within ±9° of the scene's schedule −12.5·k° (so that
  neighbouring keys stay within the wall-speed limit): the wine in the glass at the end.
- pour3d: `experiments/scenes/pour_3d.toml` (192 particles at spacing 2 cm, implicit boxes,
  240 steps of 2 substeps), its bottle turned about z by 12 keys as the 2D pour's.
- slosh: a 2D tank of implicit walls (0.5 m long, water 0.1 m deep, spacing 2 cm) pushed
  3 cm in 0.2 s, then moved by 12 translation keys (0.1 s apart, ±2.5 cm): the water's least
  kinetic energy over the last 20 steps (0.2 s) at 1.6 s.

Each method gets --seconds of wall time per seed (compiling excluded, the calls shared by
all methods compiled once). Then each run's best design, and CMA-ES's final mean, is
assessed: scored over --assess starts whose fluid is moved by 1e-4 spacings
(`Evaluators.assess`), since through these flows one rollout is one draw of a chaotic
spread and the best of many draws is partly luck. Writes results/design.json and
results/design.png (the best so far against wall time, every method and seed, and the
assessed scores at the budget's end).
"""

from __future__ import annotations

import argparse
import json
import platform
import textwrap
import time
import tomllib
from pathlib import Path

import numpy as np
from provenance import provenance

import jpbf
from jpbf.inverse import design

HERE = Path(__file__).parent
RESULTS = HERE / "results"

STEER = """
name = "steer_2d"
dim = 2
duration = 0.6
[domain]
min = [0.0, 0.0]
max = [0.6, 0.3]
[particles]
spacing = 0.01
[[fluid]]
name = "water"
min = [0.0, 0.0]
max = [0.1, 0.1]
[solver]
dt = 0.01
iterations = 3
[output]
save_every = 10
"""

SLOSH = """
name = "slosh_2d"
dim = 2
duration = 1.6
[domain]
min = [0.0, 0.0]
max = [0.7, 0.3]
[particles]
spacing = 0.02
[[fluid]]
name = "water"
min = [0.1, 0.04]
max = [0.6, 0.14]
[[static]]
name = "tank"
min = [0.06, 0.0]
max = [0.64, 0.04]
[[static]]
name = "tank"
min = [0.06, 0.04]
max = [0.1, 0.25]
[[static]]
name = "tank"
min = [0.6, 0.04]
max = [0.64, 0.25]
[solver]
dt = 0.01
iterations = 3
[output]
save_every = 10
[[motion]]
group = "tank"
[[motion.keys]]
t = 0.0
translation = [0.0, 0.0]
"""


def steer_problem(small: bool):
    data = tomllib.loads(STEER)
    data["gravity_keys"] = [{"t": 0.05 * k, "value": [0.0, -9.81]} for k in range(13)]
    scene = jpbf.scene.validate(data)
    built = jpbf.build(scene)
    variables = design.parse_variables(["gravity_keys.1-12.value.0=-6,6"])
    objective = design.Inside(built.groups["water"], (0.35, 0.0), (0.5, 0.3))
    return design.Problem(built, variables, objective, scene.steps)


def pour_problem(small: bool):
    data = tomllib.loads((HERE / "scenes" / "pour_2d.toml").read_text())
    data["duration"] = 1.2
    times = [0.1 * k for k in range(13)]
    data["motion"][0]["keys"] = [{"t": t, "rotation": [-12.5 * k]} for k, t in enumerate(times)]
    scene = jpbf.scene.validate(data)
    built = jpbf.build(scene)
    # Key k within ±9° of the scene's −12.5·k°: neighbouring keys 0.1 s apart differ by at
    # most 30.5°, within the wall-speed limit at the bottle's farthest point.
    variables = [
        design.Variable(f"motion.0.keys.{k}.rotation", -12.5 * k - 9.0, -12.5 * k + 9.0)
        for k in range(1, 13)
    ]
    glass = design.Inside(built.groups["wine"], (0.44, 0.0), (0.74, 0.15))
    return design.Problem(built, variables, glass, scene.steps)


def pour3d_problem(small: bool):
    data = tomllib.loads((HERE / "scenes" / "pour_3d.toml").read_text())
    times = [0.1 * k for k in range(13)]
    data["motion"][0]["keys"] = [
        {"t": t, "rotation": [0.0, 0.0, -12.5 * k]} for k, t in enumerate(times)
    ]
    scene = jpbf.scene.validate(data)
    built = jpbf.build(scene)
    # As the 2D pour: key k about z within ±9° of the scene's −12.5·k°.
    variables = [
        design.Variable(f"motion.0.keys.{k}.rotation.2", -12.5 * k - 9.0, -12.5 * k + 9.0)
        for k in range(1, 13)
    ]
    glass = design.Inside(built.groups["wine"], (0.44, 0.0, 0.0), (0.74, 0.15, 0.16))
    return design.Problem(built, variables, glass, scene.steps)


def slosh_problem(small: bool):
    data = tomllib.loads(SLOSH)
    keys = [{"t": 0.0, "translation": [0.0, 0.0]}, {"t": 0.2, "translation": [0.03, 0.0]}]
    keys += [{"t": 0.2 + 0.1 * k, "translation": [0.03, 0.0]} for k in range(1, 13)]
    data["motion"][0]["keys"] = keys
    scene = jpbf.scene.validate(data)
    built = jpbf.build(scene)
    variables = design.parse_variables(["motion.0.keys.2-13.translation.0=0.005,0.055"])
    calm = design.Calm(built.groups["water"], window=20)
    return design.Problem(built, variables, calm, scene.steps)


LABELS = {
    "Inside": "fraction inside at the end (best so far)",
    "Calm": "−½|v|² over the last 20 steps, J/kg (best so far)",
}

PROBLEMS = {
    "steer": steer_problem,
    "pour": pour_problem,
    "pour3d": pour3d_problem,
    "slosh": slosh_problem,
}


def summary(runs: list[dict], methods) -> dict:
    """Per method: the median over seeds of the best at the end and every seed's; where the
    runs were assessed, the same of the assessed means of their best designs (and of
    CMA-ES's final means)."""
    out = {}
    for method in methods:
        mine = [r for r in runs if r["method"] == method and r["best"]]
        bests = [r["best"][-1] for r in mine]
        out[method] = dict(median=float(np.median(bests)), seeds=bests)
        for key in ("assessed", "assessed_mean_design"):
            means = [r[key]["mean"] for r in mine if r.get(key)]
            if means:
                out[method][key] = dict(median=float(np.median(means)), seeds=means)
    return out


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["problems"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.6), squeeze=False)
    colours = plt.get_cmap("tab10")
    for ax, name in zip(axes[0], names):
        problem = result["problems"][name]
        for m, method in enumerate(result["methods"]):
            for k, run in enumerate(r for r in problem["runs"] if r["method"] == method):
                ax.step(
                    run["seconds"],
                    run["best"],
                    where="post",
                    color=colours(m),
                    alpha=0.8,
                    lw=1,
                    label=method if k == 0 else None,
                )
            # Where assessed: each run's best design as it scores over perturbed starts,
            # drawn at the budget's end (a best of many draws is partly luck).
            assessed = [
                r["assessed"]["mean"]
                for r in problem["runs"]
                if r["method"] == method and r.get("assessed")
            ]
            if assessed:
                ax.plot(
                    np.full(len(assessed), result["seconds"] * (1.03 + 0.025 * m)),
                    assessed,
                    "o",
                    ms=3.5,
                    mfc="none",
                    color=colours(m),
                    label="best designs, assessed" if m == 0 else None,
                )
        ax.axhline(problem["scene_design"], color="0.5", ls=":", lw=1, label="scene's design")
        ax.set_title(f"{name}: {problem['variables']} variables", fontsize=9)
        ax.set_xlabel("wall time, s (compiling excluded)")
        ax.set_ylabel(LABELS[problem["objective"]], fontsize=8)
        # From a little below the scene's design: the first draws' worst values say little.
        finals = [r["best"][-1] for r in problem["runs"]]
        finals += [r["assessed"]["mean"] for r in problem["runs"] if r.get("assessed")]
        low = min(problem["scene_design"], min(finals))
        ax.set_ylim(low - 0.25 * (max(finals) - low), max(finals) + 0.1 * (max(finals) - low))
    axes[0][0].legend(fontsize=7)
    footer = f"{result['command']}, {result['date']}, {result['hardware']}"
    lines = textwrap.wrap(footer, 95 * len(names))  # a narrow figure takes it in lines
    fig.text(0.01, 0.005, "\n".join(lines), fontsize=6)
    fig.tight_layout(rect=(0, 0.03 * len(lines), 1, 1))
    fig.savefig(path, dpi=120)


def estimator_variances(problem, samples: int, sigma: float, seed: int = 0) -> dict:
    """At the scene's design u0 of one problem: `samples` designs u0 + σz (z standard normal,
    box units), their exact and clipped gradients and their values; the first-order estimates
    (mean gradient) and the zeroth-order one (`design.zeroth_order`) with the variances of
    their means, the weight `design.mixed` gives the first-order part, and the gradients'
    norms."""
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal((samples, problem.dims))
    designs = problem.start[None] + sigma * noise
    evaluators = design.Evaluators(problem)
    values, _, exact = evaluators.gradients(designs)
    _, _, clipped = evaluators.gradients(designs, clipped=True)
    g0, v0 = design.zeroth_order(values, noise, sigma)
    out = dict(samples=samples, sigma=sigma, seed=seed, zeroth_order_variance=v0)
    out["zeroth_order_norm"] = float(np.linalg.norm(g0))
    for label, grads in (("exact", exact), ("clipped", clipped)):
        g1, v1 = design.first_order(grads)
        _, alpha = design.mixed(grads, values, noise, sigma)
        norms = np.linalg.norm(grads, axis=1)
        out[label] = dict(
            first_order_variance=v1,
            first_order_norm=float(np.linalg.norm(g1)),
            mixed_alpha=alpha,
            norms_min=float(norms.min()),
            norms_median=float(np.median(norms)),
            norms_max=float(norms.max()),
        )
    return out


def gradient_directions(
    problem,
    draws: int,
    nearby: int = 4,
    radius: float = 0.01,
    random: int = 4,
    seed: int = 0,
    every: int = 20,
) -> dict:
    """Whether a gradient at the scene's design u0 says where the objective rises, judged by
    the objective as `Evaluators.assess` scores it (over `draws` perturbed starts):

    - the exact, the clipped and (where the objective has a critic) the truncated gradient
      at u0 and at `nearby` designs u0 + radius·z (box units): the cosines between u0's and
      theirs (a gradient that carries information is nearly the same a hundredth of the box
      away);
    - the assessed change of the objective a step t along +ĝ and −ĝ (ĝ the unit gradient at
      u0), and along ± `random` random unit directions, for t = 0.03 and 0.1: uphill, +ĝ
      gains and −ĝ loses, more than a random direction does."""
    rng = np.random.default_rng(seed)
    u0 = problem.start
    designs = np.clip(u0[None] + radius * rng.standard_normal((nearby + 1, problem.dims)), 0, 1)
    designs[0] = u0
    evaluators = design.Evaluators(problem, every=every)
    base = evaluators.assess(u0, draws)
    out = dict(draws=draws, radius=radius, nearby=nearby, scene_design=base.as_dict())

    def change(direction, t):
        return [
            evaluators.assess(np.clip(u0 + sign * t * direction, 0, 1), draws).mean - base.mean
            for sign in (1.0, -1.0)
        ]

    steps = (0.03, 0.1)
    kinds = {"exact": {}, "clipped": dict(clipped=True)}
    if hasattr(problem.objective, "critic"):
        kinds["truncated"] = dict(truncated=True)
    for label, kind in kinds.items():
        _, over, grads = evaluators.gradients(designs, **kind)
        norms = np.linalg.norm(grads, axis=1)
        unit = grads / np.where(norms > 0, norms, 1.0)[:, None]
        out[label] = dict(
            norm=float(norms[0]),
            cosines_nearby=[float(c) for c in unit[1:] @ unit[0]],
            overflowed=bool(np.any(over)),
            along={f"{t:g}": dict(zip(("plus", "minus"), change(unit[0], t))) for t in steps},
        )
    directions = rng.standard_normal((random, problem.dims))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    out["random"] = {
        f"{t:g}": [dict(zip(("plus", "minus"), change(d, t))) for d in directions] for t in steps
    }
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", default="steer,pour,slosh")
    parser.add_argument("--methods", default="mixed,mixed_clipped,smoothed,clipped,random,cma")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--every", type=int, default=20, help="truncated: steps per window")
    parser.add_argument("--small", action="store_true", help="a smoke run")
    parser.add_argument("--out", default=str(RESULTS / "design.json"))
    parser.add_argument("--replot", action="store_true", help="the picture from --out only")
    parser.add_argument(
        "--assess",
        type=int,
        default=16,
        help="score each run's best design (and CMA-ES's final mean) over this many starts "
        "whose fluid is moved by 1e-4 spacings (0: not at all)",
    )
    parser.add_argument(
        "--variance",
        type=int,
        default=0,
        help="only this many gradients at σ = 0.05 about each problem's scene design: the "
        "estimators' variances (results/design_variance.json)",
    )
    parser.add_argument(
        "--directions",
        type=int,
        default=0,
        help="only: does the gradient at each problem's scene design point uphill, judged by "
        "designs assessed over this many starts (results/design_directions.json)",
    )
    args = parser.parse_args(argv)
    if args.replot:
        plot(json.loads(Path(args.out).read_text()), Path(args.out).with_suffix(".png"))
        return 0
    if args.variance:
        result = dict(provenance=provenance(), problems={})
        for name in args.problems.split(","):
            row = estimator_variances(PROBLEMS[name](args.small), args.variance, 0.05)
            result["problems"][name] = row
            print(name, json.dumps(row), flush=True)
        out = RESULTS / "design_variance.json"
        out.write_text(json.dumps(result, indent=1, default=float) + "\n")
        print(f"wrote {out}")
        return 0
    if args.directions:
        result = dict(
            command=f"python experiments/design.py --problems {args.problems} "
            f"--directions {args.directions}",
            date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            hardware=f"{platform.machine()} CPU, 2 cores",
            provenance=provenance(),
            problems={},
        )
        for name in args.problems.split(","):
            row = gradient_directions(PROBLEMS[name](args.small), args.directions, every=args.every)
            result["problems"][name] = row
            print(name, json.dumps(row, default=float), flush=True)
        default = args.out == parser.get_default("out")
        out = RESULTS / "design_directions.json" if default else Path(args.out)
        out.write_text(json.dumps(result, indent=1, default=float) + "\n")
        print(f"wrote {out}")
        return 0
    methods = args.methods.split(",")
    command = "python experiments/design.py " + " ".join(
        f"--{k} {v}" for k, v in vars(args).items() if v not in (False, None) and k != "out"
    )
    result = dict(
        command=command,
        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        hardware=f"{platform.machine()} CPU, 2 cores",
        provenance=provenance(),
        methods=methods,
        seconds=args.seconds,
        every=args.every,
        problems={},
    )
    for name in args.problems.split(","):
        problem = PROBLEMS[name](args.small)
        evaluators = design.Evaluators(problem, every=args.every)
        t0 = time.perf_counter()
        start = float(evaluators.values(problem.start[None])[0][0])
        print(
            f"{name}: {problem.dims} variables, {problem.steps} steps, "
            f"{problem.built.state.n_particles} particles, scene's design {start:.4f}",
            flush=True,
        )
        runs = []
        for seed in range(args.seeds):
            for method in methods:
                h = design.optimise(
                    problem, method, args.seconds, None, seed, args.batch, evaluators=evaluators
                )
                run = h.as_dict()
                line = f"  {method:9s} seed {seed}: best {h.best[-1]:.4f}, {len(h.value)} rollouts"
                if args.assess and h.best_design is not None:
                    run["assessed"] = evaluators.assess(h.best_design, args.assess).as_dict()
                    line += f", assessed {run['assessed']['mean']:.4f}"
                if args.assess and h.mean_design is not None:
                    mean = evaluators.assess(h.mean_design, args.assess).as_dict()
                    run["assessed_mean_design"] = mean
                    line += f" (its mean {mean['mean']:.4f})"
                runs.append(run)
                print(line + f" (compile {h.compile_seconds:.1f} s)", flush=True)
        result["problems"][name] = dict(
            variables=problem.dims,
            steps=problem.steps,
            particles=int(problem.built.state.n_particles),
            objective=type(problem.objective).__name__,
            scene_design=start,
            summary=summary(runs, methods),
            assessment=dict(draws=args.assess, jitter_spacings=1e-4) if args.assess else None,
            runs=runs,
            seconds_total=round(time.perf_counter() - t0, 1),
        )
        for method, s in result["problems"][name]["summary"].items():
            line = f"  {method:9s} median best {s['median']:.4f}"
            for key in ("assessed", "assessed_mean_design"):
                if key in s:
                    line += f", {key.replace('_', ' ')} {s[key]['median']:.4f}"
            print(line, flush=True)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        # Compact: the histories hold every evaluated design (thousands a run).
        out.write_text(json.dumps(result, default=float, separators=(",", ":")) + "\n")
    plot(result, Path(args.out).with_suffix(".png"))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
