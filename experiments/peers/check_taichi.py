"""Check the Taichi PBF peer against jpbf step by step on bench_peers' scene (small scale).

    .venv/bin/python experiments/peers/check_taichi.py [--spacing 0.1] [--checkpoints 1 10 50 110]

Both start from jpbf's seeded block with jpbf's constants (bench_peers.taichi_spec), jpbf
with projection walls (the peer clamps onto the box and has no wall term); at each
checkpoint it prints the largest and mean distance between the two programs' particles, each
one's mean density error max(ρ/ρ0 − 1, 0) by jpbf's estimator, the centre of mass height and
the top of the fluid. Same formulas, float32 both: the two should agree to rounding early on
and drift apart slowly (summation order differs), with the same collapse.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent


def taichi_snapshots(spec_path: str, checkpoints: list[int], out: str):
    """Runs in the peers' venv: positions at each checkpoint, into an .npz."""
    import numpy as np
    import taichi as ti

    ti.init(arch=ti.cpu, default_fp=ti.f32, cpu_max_num_threads=2, log_level=ti.WARN)
    sys.path.insert(0, str(HERE))
    from taichi_pbf import TaichiPBF

    spec = json.loads(Path(spec_path).read_text())
    sim = TaichiPBF(np.load(spec["positions"]), **spec["solver"])
    saved, step = {}, 0
    for target in checkpoints:
        while step < target:
            sim.step()
            step += 1
        saved[str(target)] = sim.positions()
    np.savez(out, **saved, capacity=json.dumps(sim.capacity_report()))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--spacing", type=float, default=0.1)
    parser.add_argument("--checkpoints", type=int, nargs="+", default=[1, 10, 50, 110])
    parser.add_argument("--peer-python", default=str(ROOT / ".venv-peers" / "bin" / "python"))
    parser.add_argument("--taichi", nargs=2, help=argparse.SUPPRESS)  # spec, out
    args = parser.parse_args()
    if args.taichi:
        taichi_snapshots(args.taichi[0], args.checkpoints, args.taichi[1])
        return

    import jax
    import jax.numpy as jnp
    import numpy as np

    import jpbf

    sys.path.insert(0, str(HERE.parent))
    from bench_peers import jpbf_density_error, taichi_spec
    from bench_step import tank_scene

    with tempfile.TemporaryDirectory() as tmp:
        spec = taichi_spec(args.spacing, Path(tmp), walls="projection")
        out = Path(tmp) / "taichi.npz"
        subprocess.run(
            [
                args.peer_python,
                __file__,
                "--taichi",
                str(spec),
                str(out),
                "--checkpoints",
                *map(str, args.checkpoints),
            ],
            check=True,
        )
        snapshots = np.load(out)
        theirs = {k: snapshots[k] for k in snapshots.files if k != "capacity"}
        capacity = json.loads(str(snapshots["capacity"]))

    scene = tank_scene(args.spacing).with_overrides({"domain.walls": "projection"})
    built = jpbf.build(scene, dtype="float32")
    sim = jpbf.Simulator(built.config)
    state, step, neighbors = built.state, 0, None
    print(
        f"{len(np.asarray(built.state.position))} particles, spacing {args.spacing}, "
        f"Taichi capacities {capacity}"
    )
    print(
        f"{'step':>5} {'max |dx| m':>10} {'mean |dx|':>10} {'err jpbf':>9} {'err taichi':>10} "
        f"{'com y jpbf':>10} {'com y ti':>9} {'top jpbf':>9} {'top ti':>7}"
    )
    for target in args.checkpoints:
        for frame in sim.frames(
            built.params, state, target, target - step, start_step=step, neighbors=neighbors
        ):
            pass
        state, step, neighbors = jax.tree_util.tree_map(jnp.asarray, frame.state), target, None
        mine = np.asarray(state.position)
        other = theirs[str(target)]
        distance = np.linalg.norm(mine - other, axis=1)
        print(
            f"{target:5d} {distance.max():10.2e} {distance.mean():10.2e} "
            f"{jpbf_density_error(mine, args.spacing):9.5f} "
            f"{jpbf_density_error(other, args.spacing):10.5f} "
            f"{mine[:, 1].mean():10.4f} {other[:, 1].mean():9.4f} "
            f"{mine[:, 1].max():9.4f} {other[:, 1].max():7.4f}"
        )


if __name__ == "__main__":
    main()
