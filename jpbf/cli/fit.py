"""`jpbf fit`: fit parameters to an observation file or a trajectory."""

from __future__ import annotations

import os
import sys

from jpbf.cli.common import (
    EXIT_FAILED,
    UsageError,
    _pair,
    _set_values,
    writable_output,
)


def add_parser(sub) -> None:
    fit = sub.add_parser(
        "fit", help="fit scene parameters to an observation file or a target trajectory"
    )
    fit.add_argument(
        "target",
        help="an observation (front or height CSV, occupancy HDF5; see docs/fitting.md) "
        "or a jpbf trajectory",
    )
    fit.add_argument("--scene", required=True, help="the scene to simulate (name or TOML path)")
    fit.add_argument(
        "--params",
        required=True,
        help="comma-separated scene keys, e.g. physics.vorticity,physics.viscosity",
    )
    fit.add_argument(
        "--loss",
        choices=("positions", "occupancy", "height", "front"),
        help="for a trajectory target: its positions (the default) or what an observation "
        "of that kind would see",
    )
    fit.add_argument(
        "--bounds",
        action="append",
        default=[],
        metavar="KEY=LO,HI",
        help="the box a parameter is searched in (defaults per parameter: docs/fitting.md)",
    )
    fit.add_argument(
        "--design", default="sobol", choices=("sobol", "lhs", "grid"), help="the global pass"
    )
    fit.add_argument(
        "--design-points",
        type=int,
        help="design size (default 16·2^(p−1) for p values; 0: one local fit from the start)",
    )
    fit.add_argument("--starts", type=int, default=3, help="local fits from the best points")
    fit.add_argument(
        "--horizons",
        default="0.25,0.5,0.75,1",
        help="continuation: fractions of the observation times fitted in turn, stopping where "
        "the landscape turns rough",
    )
    fit.add_argument("--noise", type=float, help="the observation noise's standard deviation")
    fit.add_argument("--steps", type=int, help="fit the observation times up to step N only")
    fit.add_argument("--iterations", type=int, default=30, help="L-BFGS-B iterations per stage")
    fit.add_argument(
        "--window",
        type=int,
        metavar="FRAMES",
        help="multiple shooting, trajectory targets only: restart from the target's stored "
        "particle state every FRAMES frames",
    )
    fit.add_argument(
        "--precision",
        choices=("float32", "float64"),
        help="default: a trajectory's own; float32 for an observation",
    )
    fit.add_argument("--seed", type=int, default=0, help="of the design")
    fit.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scene key (e.g. the starting values)",
    )
    fit.add_argument("--out", required=True, help="JSON file for the fitted values and histories")
    fit.add_argument("--force", action="store_true", help="overwrite an existing --out")


def cmd_fit(args) -> int:
    import json

    from jpbf import scene as scene_mod
    from jpbf.inverse import identify, observe

    out = writable_output(args.out, args.force)  # checked before the fit: nothing is lost
    kind = observe.file_kind(args.target)
    if kind == "trajectory":
        from jpbf.io import stored_run

        precision = args.precision or stored_run(args.target)[1]
    else:
        precision = args.precision or "float32"
        if args.window is not None:
            raise UsageError(
                f"--window restarts from stored particle states, which a {kind} observation "
                "does not hold; fit the whole horizon (with --horizons) instead"
            )
    if precision == "float64":
        from jpbf.simulate.runner import enable_float64

        enable_float64()
    scene = scene_mod.load(args.scene, _set_values(args.set))
    keys = [k.strip() for k in args.params.split(",") if k.strip()]
    document = {"scene": scene.data["name"], "params": keys}
    if args.window is not None:
        document.update(_fit_windows(args, scene, keys))
    else:
        try:
            horizons = [float(f) for f in args.horizons.split(",")]
        except ValueError:
            raise UsageError(f"--horizons expects fractions like 0.5,1, got '{args.horizons}'")
        if not all(0 < f <= 1 for f in horizons):
            raise UsageError(f"--horizons fractions must lie in (0, 1], got '{args.horizons}'")
        ident, described = identify.prepare(
            args.target,
            scene,
            keys,
            args.loss,
            _bounds(args.bounds),
            precision,
            args.noise,
            args.steps,
        )
        result = identify.identify(
            ident,
            args.design,
            args.design_points,
            args.starts,
            horizons,
            args.iterations,
            args.seed,
            report=lambda line: print(line, flush=True),
        )
        document.update(described)
        keyed = _scene_keys(ident.names, keys)
        checks = result.checks
        for name in ("relative_standard_errors", "sensitivity_per_10_percent"):
            per = checks["identifiable"][name]
            checks["identifiable"][name] = {keyed(k): v for k, v in per.items()}
        document.update(
            values=dict(zip(keys, result.values.values())),
            standard_errors={keyed(k): e for k, e in result.standard_errors.items()},
            loss=result.loss,
            loss_rms=result.rms,
            success=result.success,
            reason=result.reason,
            checks=checks,
            fitted_steps=result.stages["fitted_steps"],
            loss_history=result.stages.pop("loss_history"),
            grad_norm_history=result.stages.pop("grad_norm_history"),
            stages=result.stages,
            evaluations=result.evaluations,
            seconds=result.seconds,
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(document, indent=1, default=float))
    os.replace(tmp, out)  # atomic: a reader never sees half a file
    shown = ", ".join(f"{k}={v}" for k, v in document["values"].items())
    if "loss_rms" in document:
        errors = ", ".join(
            f"{k} ±{e['relative']:.1%}"
            for k, e in document["standard_errors"].items()
            if "relative" in e
        )
        print(
            f"fitted {shown} (relative standard errors: {errors}): residual "
            f"{document['loss_rms']:.4g} {document['units']} RMS, loss {document['loss']:.4g} "
            f"of the observation's spread², over {document['fitted_steps']} of "
            f"{document['steps']} steps -> {out}"
        )
        horizon = document["checks"]["horizon"]
        if horizon.get("growth_per_step"):
            print(
                f"horizon: sensitivity grows e^{horizon['growth_per_step']:.3f} per step; a "
                f"10 % change moves the observation by its spread from about step "
                f"{horizon['predictable_steps']}"
                + (" (fitted past it)" if horizon.get("past_predictable") else ""),
            )
        if document["fitted_steps"] < document["steps"]:
            print(
                f"note: beyond step {document['fitted_steps']} the landscape is rough (the flow "
                "is chaotic there): the later observations were not fitted",
                file=sys.stderr,
            )
    else:
        print(f"fitted {shown} -> {out}")
    if not document["success"]:
        print(f"warning: the fit is not trustworthy: {document['reason']}", file=sys.stderr)
    if document.get("neighbors_overflowed"):
        print(
            "error: the neighbour list overflowed at the fitted values; the fit is not trustworthy",
            file=sys.stderr,
        )
        return EXIT_FAILED
    return 0


def _scene_keys(names, keys):
    """A Params field's flat name ("viscosity", "gravity[1]") as the scene key it was fitted
    under ("physics.viscosity", "physics.gravity[1]"): FIT.json keys everything as `values`."""
    key_of = dict(zip(names, keys))

    def keyed(flat: str) -> str:
        base, bracket, rest = flat.partition("[")
        return key_of.get(base, base) + bracket + rest

    return keyed


def _bounds(items) -> dict:
    """--bounds KEY=LO,HI strings -> {key: (lo, hi)}."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        low, high = _pair(value, "--bounds", "KEY=LO,HI", shown=item)
        if not sep or not key.strip():
            raise UsageError(f"--bounds expects KEY=LO,HI, got '{item}'")
        out[key.strip()] = (low, high)
    return out


def _fit_windows(args, scene, keys) -> dict:
    """Multiple shooting from a trajectory's stored states: one local fit (`fit_trajectory`)."""
    from jpbf.inverse import fit as fit_mod

    def report(iteration, loss, values, grad_norm):
        shown = ", ".join(f"{k}={v}" for k, v in zip(keys, values.values()))
        print(
            f"iteration {iteration}: loss {loss:.6g}  {shown}  |grad| {grad_norm:.3g}", flush=True
        )

    result, info = fit_mod.fit_trajectory(
        args.target,
        scene,
        keys,
        args.loss or "positions",
        args.steps,
        args.iterations,
        report,
        window=args.window,
    )
    return {
        "target": str(args.target),
        "kind": info.pop("loss"),
        **info,
        "values": dict(zip(keys, result.values.values())),
        "loss_history": result.loss_history,
        "grad_norm_history": result.grad_norm_history,
        "success": result.success,
        "reason": "" if result.success else result.message,
        "message": result.message,
        "evaluations": result.evaluations,
    }
