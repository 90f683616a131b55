"""`jpbf design`: the motion keys, gravity keys or parameters that maximise an objective."""

from __future__ import annotations

import os

from jpbf.cli.common import UsageError, _set_values, writable_output


def add_parser(sub) -> None:
    design = sub.add_parser(
        "design", help="optimise motion keys, gravity keys or parameters against an objective"
    )
    design.add_argument("scene", help="a scene name or TOML path")
    design.add_argument(
        "--vars",
        action="append",
        required=True,
        metavar="KEY=LO,HI",
        help="a design variable and its box; an index may be a range, e.g. "
        "motion.0.keys.1-12.rotation=-150,0 or gravity_keys.1-6.value.0=-5,5",
    )
    design.add_argument(
        "--objective",
        required=True,
        choices=("inside", "calm"),
        help="inside: the fraction of --group inside --region at the end (maximised); "
        "calm: the least kinetic energy of --group over the last --window steps",
    )
    design.add_argument("--group", required=True, help="the fluid group the objective counts")
    design.add_argument(
        "--region",
        metavar="LO,...,HI,...",
        help="inside's box: its low corner then its high corner, m (2·dim numbers)",
    )
    design.add_argument(
        "--window",
        type=int,
        help="steps the objective is averaged over (default: inside 1, calm 20)",
    )
    design.add_argument(
        "--method",
        default="mixed",
        help="comma-separated: exact, clipped, restarts, truncated, smoothed, zeroth, mixed, "
        "mixed_clipped, random, cma, cma_gradient (default mixed; several are run one after "
        "another at the same budget)",
    )
    design.add_argument("--seconds", type=float, help="wall time per method and seed")
    design.add_argument("--rollouts", type=int, help="evaluated designs per method and seed")
    design.add_argument("--seeds", type=int, default=1, help="seeds per method (0, 1, …)")
    design.add_argument("--batch", type=int, default=4, help="designs per vmapped batch")
    design.add_argument("--sigma", type=float, default=0.05, help="smoothing, box units")
    design.add_argument("--learning-rate", type=float, default=0.05, help="Adam's, box units")
    design.add_argument("--clip", type=float, default=1.0, help="clipped: per-step clip")
    design.add_argument(
        "--every", type=int, default=20, help="truncated: steps per window (inside only)"
    )
    design.add_argument(
        "--patience",
        type=int,
        default=20,
        help="restarts: steps without a new best before an ascent restarts",
    )
    design.add_argument(
        "--assess",
        type=int,
        default=16,
        help="score each run's best design over this many starts whose fluid is moved by "
        "1e-4 spacings, and pick the winner by that mean (0: by the best single rollout)",
    )
    design.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="scene overrides"
    )
    design.add_argument("--out", required=True, help="the result (JSON)")
    design.add_argument("--force", action="store_true", help="overwrite an existing --out")


def _objective(args, built, dim):
    from jpbf.inverse import design

    if args.group not in built.groups:
        known = ", ".join(sorted(built.groups))
        raise UsageError(f"--group '{args.group}' is no group of the scene (groups: {known})")
    group = built.groups[args.group]
    if args.objective == "inside":
        if args.region is None:
            raise UsageError("--objective inside needs --region LO,...,HI,...")
        try:
            numbers = [float(v) for v in args.region.split(",")]
        except ValueError:
            numbers = []
        if len(numbers) != 2 * dim or any(a >= b for a, b in zip(numbers[:dim], numbers[dim:])):
            raise UsageError(
                f"--region expects {2 * dim} numbers, the low corner below the high one, "
                f"got '{args.region}'"
            )
        return design.Inside(
            group, tuple(numbers[:dim]), tuple(numbers[dim:]), window=args.window or 1
        )
    return design.Calm(group, window=args.window or 20)


def cmd_design(args) -> int:
    import json
    import sys
    import time

    import numpy as np

    from jpbf.inverse import design
    from jpbf.scene import build, load

    out = writable_output(args.out, args.force, ".json")
    methods = [m.strip() for m in args.method.split(",") if m.strip()]
    unknown = [m for m in methods if m not in design.METHODS]
    if unknown or not methods:
        raise UsageError(
            f"--method: unknown {', '.join(unknown) or '(none)'}; "
            f"choose from {', '.join(design.METHODS)}"
        )
    if args.seconds is None and args.rollouts is None:
        raise UsageError("give a budget: --seconds, --rollouts or both")
    if args.batch < 2:
        raise UsageError("--batch must be at least 2")
    if args.assess < 0 or args.assess == 1:
        raise UsageError("--assess must be 0 (off) or at least 2 starts")
    if args.every < 1:
        raise UsageError("--every must be at least 1 step")
    scene = load(args.scene, _set_values(args.set))
    built = build(scene)
    variables = design.parse_variables(args.vars)
    objective = _objective(args, built, scene.data["dim"])
    if "truncated" in methods and not hasattr(objective, "critic"):
        raise UsageError(
            f"--method truncated needs an objective with a critic ({args.objective} has none)"
        )
    problem = design.Problem(built, variables, objective, scene.steps)
    evaluators = design.Evaluators(problem, args.clip, args.every)
    start_value = float(evaluators.values(problem.start[None])[0][0])
    print(
        f"{scene.data.get('name', 'scene')}: {problem.dims} variables, {scene.steps} steps, "
        f"{built.state.n_particles} particles; the scene's design scores {start_value:.4g}"
    )
    runs, assessed = [], {}
    for seed in range(args.seeds):
        for method in methods:
            history = design.optimise(
                problem,
                method,
                args.seconds,
                args.rollouts,
                seed,
                args.batch,
                args.sigma,
                args.learning_rate,
                args.clip,
                evaluators,
                patience=args.patience,
            )
            runs.append(history)
            best = history.best[-1] if history.best else float("nan")
            line = (
                f"  {method:9s} seed {seed}: best {best:.4g} after {len(history.value)} "
                f"rollouts, {history.seconds[-1] if history.seconds else 0:.1f} s "
                f"(+{history.compile_seconds:.1f} s compiling)"
            )
            if args.assess and history.best_design is not None:
                score = evaluators.assess(history.best_design, args.assess)
                assessed[id(history)] = score
                line += f"; assessed {score.mean:.4g} ± {score.standard_error:.2g}"
            print(line)
    finished = [h for h in runs if h.best_design is not None]
    if not finished:
        raise UsageError("no design was evaluated within the budget; raise --seconds")
    if assessed:  # through a chaotic flow the best single rollout is partly luck
        scored = [h for h in finished if np.isfinite(assessed[id(h)].mean)]
        winner = max(scored or finished, key=lambda h: assessed[id(h)].mean)
    else:
        winner = max(finished, key=lambda h: h.best[-1])
    overrides = problem.overrides(winner.best_design)
    document = dict(
        scene=scene.data.get("name", "scene"),
        command="jpbf design " + " ".join(sys.argv[2:]),
        date=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        variables=[dict(key=v.key, low=v.low, high=v.high) for v in variables],
        objective=dict(
            kind=args.objective, group=args.group, region=args.region, window=problem.window
        ),  # fmt: skip
        steps=scene.steps,
        scene_design=dict(values=problem.scene_values.tolist(), objective=start_value),
        best=dict(
            method=winner.method,
            seed=winner.seed,
            objective=winner.as_dict()["best"][-1],  # as its run records it
            values=dict(zip([v.key for v in variables], problem.values_of(winner.best_design))),
            overrides=overrides,
            assessed=assessed[id(winner)].as_dict() if assessed else None,
        ),
        runs=[
            h.as_dict() | ({"assessed": assessed[id(h)].as_dict()} if id(h) in assessed else {})
            for h in runs
        ],
    )
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(document, indent=1, default=float))
    os.replace(tmp, out)  # atomic: a reader never sees half a file
    score = f", assessed {assessed[id(winner)].mean:.4g}" if assessed else ""
    print(f"best {winner.best[-1]:.4g}{score} ({winner.method}, seed {winner.seed}) -> {out}")
    print(f"run it: jpbf run {args.scene} {_set_options(overrides)}")
    return 0


def _set_options(overrides: dict) -> str:
    """`--set KEY=VALUE` options for overrides, numbers to 7 significant digits, no spaces."""

    def shown(value):
        if isinstance(value, list):
            return "[" + ",".join(shown(v) for v in value) + "]"
        return f"{value:.7g}"

    return " ".join(f"--set {k}={shown(v)}" for k, v in overrides.items())
