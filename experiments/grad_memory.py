"""Reverse-mode memory and time against rollout length, for each checkpointing mode.

    python experiments/grad_memory.py [--particles 5000] [--steps 10 50 200] [--time]
                                      [--pairs auto|native|jax]

Memory is XLA's own accounting of the compiled gradient (`memory_analysis()`: temporary
buffers plus arguments and outputs), exact for this compiler without running anything.
With --time the gradient is also run (best of --repeats after a warm-up, forward rollout
timed beside it) wherever its memory fits under --max-gib. The scene is the 3D dam break at
about --particles particles, float32, 4 iterations, on the --pairs backend (the native
iterations' and XSPH's reverse mode is their compiled VJP). Writes
results/grad_memory.json (or --out) and, with --time, a PNG of both against steps next to it.
"""

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from provenance import provenance

import jpbf


def compiled_gradient(sim, params, state, neighbors, steps, mode):
    def loss(p):
        final, _ = sim.rollout(p, state, neighbors, steps, checkpoint=mode)
        return jnp.mean(final.position[:, 0])

    compiled = jax.jit(jax.grad(loss)).lower(params).compile()
    m = compiled.memory_analysis()
    return compiled, m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes


def best_seconds(fn, repeats):
    jax.block_until_ready(fn())  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times)


def plot(rows, modes, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
    for mode in modes:
        steps = [r["steps"] for r in rows]
        left.loglog(steps, [r[mode] for r in rows], "o-", label=mode)
        timed = [(r["steps"], r[f"{mode}_s"]) for r in rows if r.get(f"{mode}_s")]
        if timed:
            right.loglog(*zip(*timed), "o-", label=f"gradient, {mode}")
    forward = [(r["steps"], r["forward_s"]) for r in rows if r.get("forward_s")]
    right.loglog(*zip(*forward), "k--", label="forward rollout")
    left.set(
        xlabel="steps", ylabel="MiB (compiled gradient)", title=f"{rows[0]['particles']} particles"
    )
    right.set(xlabel="steps", ylabel="seconds", title="wall time, best of repeats")
    left.legend()
    right.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--particles", type=int, default=5000)
    parser.add_argument("--steps", type=int, nargs="+", default=[10, 50, 200])
    parser.add_argument("--modes", nargs="+", default=["none", "step", "nested"])
    parser.add_argument("--time", action="store_true", help="also run and time each gradient")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-gib", type=float, default=4.0, help="time only gradients below this")
    parser.add_argument("--pairs", default="auto", help="solver.pair_backend")
    parser.add_argument(
        "--out", default=str(Path(__file__).parent / "results" / "grad_memory.json")
    )
    args = parser.parse_args()
    spacing = (0.4 * 0.8 * 0.6 / args.particles) ** (1 / 3)
    built = jpbf.build(
        jpbf.load("dam_break", {"particles.spacing": spacing, "solver.pair_backend": args.pairs})
    )
    sim = jpbf.Simulator(built.config)
    neighbors = sim.allocate(built.state)
    rows = []
    print(f"{built.state.n_particles} particles; MiB of the compiled gradient per mode")
    print(f"{'steps':>6} " + " ".join(f"{m:>8}" for m in args.modes))
    for steps in args.steps:
        row = {"steps": steps, "particles": built.state.n_particles}
        for mode in args.modes:
            compiled, size = compiled_gradient(
                sim, built.params, built.state, neighbors, steps, None if mode == "none" else mode
            )
            row[mode] = size / 2**20
            if args.time and size < args.max_gib * 2**30:
                row[f"{mode}_s"] = best_seconds(lambda: compiled(built.params), args.repeats)
        if args.time:
            forward = jax.jit(lambda p: sim.rollout(p, built.state, neighbors, steps)[0].position)
            row["forward_s"] = best_seconds(lambda: forward(built.params), args.repeats)
        rows.append(row)
        timing = (
            "  s: "
            + " ".join(f"{row.get(m + '_s', float('nan')):7.2f}" for m in args.modes)
            + f"  forward {row['forward_s']:.2f}"
            if args.time
            else ""
        )
        print(f"{steps:6d} " + " ".join(f"{row[m]:8.0f}" for m in args.modes) + timing, flush=True)
    out = Path(args.out)
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"provenance": provenance(), "rows": rows}, indent=1))
    if args.time:
        plot(rows, args.modes, out.with_suffix(".png"))


if __name__ == "__main__":
    main()
