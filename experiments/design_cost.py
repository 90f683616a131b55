"""What a design gradient costs against a forward rollout, per problem of experiments/design.py:
the primitives a rollout step traces to (forward, and the gradient's forward and backward
scans; inner loops counted times their length), and the median wall time of a forward
rollout and of a clipped gradient at one design (the scene's), after compiling.

    python experiments/design_cost.py [--problems slosh,steer] [--rounds 7] [--out FILE]

Writes results/design_cost.json (or --out). The primitive counts are the jaxpr's, before XLA fuses
them: on a CPU a backward pass of many small operations is bound by their number.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import design as experiment
import jax
import jax.numpy as jnp
import numpy as np
from provenance import provenance

from jpbf.inverse import design

RESULTS = Path(__file__).parent / "results"


def _inner(eqn):
    """The jaxprs an equation holds (a loop's body, a branch, a call)."""
    for value in eqn.params.values():
        for item in value if isinstance(value, (tuple, list)) else [value]:
            jaxpr = getattr(item, "jaxpr", item)
            if hasattr(jaxpr, "eqns"):
                yield jaxpr


def primitives(jaxpr) -> int:
    """Primitives a jaxpr runs, an inner scan's counted times its length."""
    total = 0
    for eqn in jaxpr.eqns:
        inner = list(_inner(eqn))
        if not inner:
            total += 1
        times = eqn.params.get("length", 1) if eqn.primitive.name == "scan" else 1
        total += times * sum(primitives(j) for j in inner)
    return total


def rollout_scans(jaxpr, steps: int) -> list[int]:
    """Per scan over the rollout's steps (length ≥ steps/2), its primitives a step."""
    out = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan" and eqn.params["length"] >= steps // 2:
            out.append(primitives(eqn.params["jaxpr"].jaxpr))
        else:
            for inner in _inner(eqn):
                out += rollout_scans(inner, steps)
    return out


def measure(name: str, rounds: int) -> dict:
    problem = experiment.PROBLEMS[name](False)
    dtype = problem.built.params.dt.dtype
    u = jnp.asarray(problem.start, dtype)
    clip = jnp.asarray(1.0, dtype)
    forward = rollout_scans(jax.make_jaxpr(problem.value)(u).jaxpr, problem.steps)
    grad = jax.value_and_grad(lambda v: problem.value(v, clip), has_aux=True)
    backward = rollout_scans(jax.make_jaxpr(grad)(u).jaxpr, problem.steps)
    calls = design.Evaluators(problem)
    designs = np.asarray(problem.start)[None]
    t0 = time.perf_counter()
    calls.values(designs)
    calls.gradients(designs, clipped=True)
    compile_seconds = time.perf_counter() - t0
    forward_s, gradient_s = [], []
    for _ in range(rounds):  # interleaved, so that the machine's drift falls on both
        t = time.perf_counter()
        calls.values(designs)
        forward_s.append(time.perf_counter() - t)
        t = time.perf_counter()
        calls.gradients(designs, clipped=True)
        gradient_s.append(time.perf_counter() - t)
    row = {
        "problem": name,
        "steps": problem.steps,
        "forward_primitives_per_step": forward,
        "gradient_primitives_per_step": backward,
        "compile_seconds": compile_seconds,
        "forward_seconds": float(np.median(forward_s)),
        "gradient_seconds": float(np.median(gradient_s)),
    }
    row["gradient_over_forward"] = row["gradient_seconds"] / row["forward_seconds"]
    print(json.dumps(row), flush=True)
    return row


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", default="slosh,steer")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--out", default=str(RESULTS / "design_cost.json"))
    args = parser.parse_args()
    rows = [measure(name, args.rounds) for name in args.problems.split(",")]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"provenance": provenance(), "problems": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
