"""Inverse design of a pour: the tilt schedule that puts the most wine into the glass, by
gradient ascent through the whole rollout against a random search of as many rollouts.

    python experiments/pour_design.py [--rollouts 16] [--batch 4] [--seed 0] [--clip 1.0]
                                      [--step 10] [--small] [--video]

Problem (`experiments/scenes/pour_2d.toml`): a 2D bottle turned about its body's centre by
four keys (0.15, 0.45, 0.75, 1.05 s); the design is their four angles. The objective is the
fraction of the wine inside the glass at 1.2 s (240 steps of 2 substeps), counted softly
(a product of logistic steps one spacing wide at the glass's walls and rim) so that it has a
gradient. Every design keeps the bottle's fastest point within the scene's speed limit
(`scene.build.MAX_WALL_STEP` spacings per substep): the change of angle between keys is
clipped to it.

- Gradient ascent: `jax.value_and_grad` of the objective through the step-checkpointed
  rollout, then --step degrees along the normalised gradient (halved after a step that lost),
  projected onto the limits; one
  rollout (forward and backward) per iteration, from the scene's schedule. Twice: with the
  exact gradient, and with the gradient clipped to a norm of --clip where it flows back into
  each step's state (`Simulator.rollout(clip=...)`: no longer the exact gradient, but one
  that does not grow with the chaos of 240 steps).
- Random search: designs drawn uniformly within the limits, as vmapped batches of --batch,
  once per seed (--seeds), and once more given the clipped ascent's wall time instead of its
  number of rollouts.

Both are charged one rollout per objective value; wall times are reported beside. Writes
results/pour_design.json and .png, and with --video the best design found (by any of them)
as results/pour_design.mp4, and the starting schedule's pour as pour_design_start.mp4.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from provenance import provenance

import jpbf
from jpbf.physics import neighbors as nbr

HERE = Path(__file__).parent
RESULTS = HERE / "results"
SCENE = HERE / "scenes" / "pour_2d.toml"
GLASS = dict(left=0.44, right=0.74, rim=0.15)  # the glass's inside, m (pour_2d.toml)
KEYS = slice(1, 5)  # the designed keys (key 0, at rest at t = 0, stays)


class Pour:
    """The objective and its limits on one built scene."""

    def __init__(self, overrides: dict | None = None):
        import importlib

        self.scene = jpbf.load(str(SCENE), overrides or {})
        self.built = jpbf.build(self.scene)
        self.sim = jpbf.simulator_for(self.built.config)
        self.wine = jnp.asarray(self.built.groups["wine"])
        self.spacing = self.scene.data["particles"]["spacing"]
        state = self.built.state
        # Lists with room for any design's impact: twice what the starting schedule needs.
        probe = self.sim.allocate_for(self.built.params, state, self.scene.steps)
        self.neighbors = self.sim.allocate(state, 2 * nbr.capacity(probe))
        keys = self.scene.data["motion"][0]["keys"]
        self.times = np.array([k["t"] for k in keys])
        self.start = np.array([k["rotation"][0] for k in keys])[KEYS]
        # The most a key may turn from the one before: the scene's speed limit at the
        # bottle's farthest point from its pivot.
        build = importlib.import_module("jpbf.scene.build")
        bottle = np.asarray(state.motion_origin)[self.built.groups["bottle"]]
        reach = np.linalg.norm(bottle - self.scene.data["motion"][0]["pivot"], axis=1).max()
        solver = self.scene.data["solver"]
        per_second = build.MAX_WALL_STEP * self.spacing * solver["substeps"] / solver["dt"]
        self.max_turn = (
            0.95 * np.degrees(per_second / reach) * np.diff(self.times)[KEYS.start - 1 :]
        )

    def feasible(self, angles):
        """`angles` with each key's turn from the one before clipped to the limit."""
        angles = np.asarray(angles, float)
        out, previous = np.empty_like(angles), 0.0
        for k, (a, limit) in enumerate(zip(angles, self.max_turn)):
            out[k] = previous + np.clip(a - previous, -limit, limit)
            previous = out[k]
        return out

    def params(self, angles):
        rotation = self.built.params.motion_rotation.at[0, KEYS, 0].set(angles)
        return self.built.params.replace(motion_rotation=rotation)

    def objective(self, angles, clip=None):
        """Soft fraction of the wine inside the glass at the end (and the final lists);
        `clip`: the rollout's per-step gradient clipping (`Simulator.rollout`)."""
        final, lists = self.sim.rollout(
            self.params(angles), self.built.state, self.neighbors, self.scene.steps, clip=clip
        )
        x, y = final.position[:, 0], final.position[:, 1]
        w = self.spacing
        inside = (
            jax.nn.sigmoid((x - GLASS["left"]) / w)
            * jax.nn.sigmoid((GLASS["right"] - x) / w)
            * jax.nn.sigmoid((GLASS["rim"] - y) / w)
        )
        return jnp.sum(jnp.where(self.wine, inside, 0.0)) / jnp.sum(self.wine), lists


def gradient_ascent(pour: Pour, rollouts: int, clip=None, step: float = 10.0):
    """Projected ascent along the normalised gradient, `step` degrees a rollout."""
    value_and_grad = jax.jit(jax.value_and_grad(lambda a: pour.objective(a, clip), has_aux=True))
    angles, history, t0 = pour.start.copy(), [], time.perf_counter()
    for _ in range(rollouts):
        (value, lists), grad = value_and_grad(jnp.asarray(angles, pour.built.params.dt.dtype))
        grad = np.asarray(grad, float)
        history.append(
            {
                "angles": angles.tolist(),
                "objective": float(value),
                "gradient": grad.tolist(),
                "overflowed": bool(nbr.overflowed(lists)),
                "seconds": time.perf_counter() - t0,
            }
        )
        norm = np.linalg.norm(grad)
        if not np.isfinite(norm) or norm == 0:
            break
        if len(history) > 1 and history[-1]["objective"] < history[-2]["objective"]:
            step /= 2  # overshot: shorter steps from here
        angles = pour.feasible(angles + step * grad / norm)
    return history


def random_search(pour: Pour, rollouts: int, batch: int, seed: int, batched=None):
    """`rollouts` designs drawn uniformly within the limits, evaluated `batch` at a time by
    `batched` (default: the jitted, vmapped objective)."""
    rng = np.random.default_rng(seed)
    batched = batched or jax.jit(jax.vmap(lambda a: pour.objective(a)[0]))
    history, t0 = [], time.perf_counter()
    draws = []
    for _ in range(rollouts):
        turns = rng.uniform(-1.0, 1.0, len(pour.max_turn)) * pour.max_turn
        draws.append(np.cumsum(turns))
    for first in range(0, rollouts, batch):
        chunk = np.asarray(draws[first : first + batch])
        values = np.asarray(batched(jnp.asarray(chunk, pour.built.params.dt.dtype)))
        for angles, value in zip(chunk, values):
            history.append(
                {
                    "angles": angles.tolist(),
                    "objective": float(value),
                    "seconds": time.perf_counter() - t0,
                }
            )
    return history


def render(pour: Pour, angles, path: Path):
    from jpbf import io
    from jpbf.viz import render as render_mod

    overrides = {f"motion.0.keys.{k}.rotation": [float(a)] for k, a in zip(range(1, 5), angles)}
    scene = pour.scene.with_overrides({**overrides, "output.save_every": 4})
    with tempfile.TemporaryDirectory() as tmp:
        trajectory = Path(tmp) / "pour.h5"
        jpbf.run(scene, trajectory, force=True, progress=False)
        with io.Trajectory(trajectory) as t:
            render_mod.render_video(t, range(t.n_frames), path, fps=25)
    return path


def plot(report: dict) -> None:
    """results/pour_design.png: best so far against rollouts (random search: its first seed,
    and the range of the best over all seeds at the end)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for name, run in report["runs"].items():
        if name.startswith("random search, seed"):
            continue
        values = [h["objective"] for h in run["history"]]
        rollouts = range(1, len(values) + 1)
        (line,) = ax.plot(rollouts, np.maximum.accumulate(values), label=f"{name}, best so far")
        ax.plot(rollouts, values, ".", color=line.get_color(), alpha=0.5)
    spread = report["random_search_best_over_seeds"]
    n = len(report["runs"]["random search"]["history"])
    ax.errorbar(
        [n + 0.3],
        [spread["median"]],
        yerr=[[spread["median"] - spread["min"]], [spread["max"] - spread["median"]]],
        fmt="s",
        color="0.3",
        capsize=3,
        label=f"random search's best over {spread['seeds']} seeds (median, range)",
    )
    ax.set_xlabel("rollouts")
    ax.set_ylabel("wine in the glass at the end (fraction)")
    ax.legend(fontsize=7)
    ax.set_title("pour_2d: tilt schedule by gradient ascent and by random search", fontsize=9)
    fig.text(
        0.01, 0.01, f"{report['command']}, {report['date']}, {report['machine']} CPU", fontsize=6
    )
    fig.tight_layout()
    fig.savefig(RESULTS / "pour_design.png", dpi=120)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=16)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seeds", type=int, default=5, help="random searches, one per seed")
    parser.add_argument("--small", action="store_true", help="fewer steps, for a smoke run")
    parser.add_argument("--video", action="store_true")
    parser.add_argument("--clip", type=float, default=1.0, help="per-step gradient clip")
    parser.add_argument("--step", type=float, default=10.0, help="degrees per ascent step")
    args = parser.parse_args()
    pour = Pour({"duration": 0.6} if args.small else None)
    runs = {}
    for name, clip in (("gradient", None), ("clipped gradient", args.clip)):
        start = time.perf_counter()
        history = gradient_ascent(pour, args.rollouts, clip=clip, step=args.step)
        runs[name] = {"history": history, "seconds": time.perf_counter() - start, "clip": clip}
    for seed in range(args.seed, args.seed + args.seeds):
        start = time.perf_counter()
        history = random_search(pour, args.rollouts, args.batch, seed)
        name = "random search" if seed == args.seed else f"random search, seed {seed}"
        runs[name] = {"history": history, "seconds": time.perf_counter() - start, "seed": seed}
    # Random search given the clipped ascent's wall time instead of its rollouts.
    per_rollout = runs["random search"]["seconds"] / args.rollouts
    budget = int(runs["clipped gradient"]["seconds"] / per_rollout) // args.batch * args.batch
    start = time.perf_counter()
    history = random_search(pour, max(budget, args.batch), args.batch, args.seed + 1000)
    equal_time = {"history": history, "seconds": time.perf_counter() - start}
    for run in [*runs.values(), equal_time]:
        run["best"] = max(run["history"], key=lambda h: h["objective"])
    bests = [r["best"]["objective"] for n, r in runs.items() if n.startswith("random")]
    report = {
        "command": "python experiments/pour_design.py "
        + " ".join(f"--{k} {v}" for k, v in vars(args).items() if v not in (False, None)),
        "date": time.strftime("%Y-%m-%d"),
        "provenance": provenance(),
        "machine": f"{platform.machine()}, 2 cores",
        "particles": int(pour.built.state.n_particles),
        "wine_particles": int(np.sum(pour.built.groups["wine"])),
        "steps": pour.scene.steps,
        "substeps": pour.scene.data["solver"]["substeps"],
        "max_turn_degrees": pour.max_turn.tolist(),
        "start": {
            "angles": pour.start.tolist(),
            "objective": runs["gradient"]["history"][0]["objective"],
        },
        "runs": runs,
        "random_search_best_over_seeds": {
            "median": float(np.median(bests)),
            "min": min(bests),
            "max": max(bests),
            "seeds": len(bests),
        },
        "random_search_equal_time": {
            "rollouts": len(equal_time["history"]),
            "seconds": equal_time["seconds"],
            "best": equal_time["best"],
        },
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "pour_design.json").write_text(json.dumps(report, indent=1))
    print(f"start {report['start']['objective']:.3f}, {args.rollouts} rollouts each:")
    spread = report["random_search_best_over_seeds"]
    print(
        f"  random search's best over {spread['seeds']} seeds: median {spread['median']:.3f} "
        f"({spread['min']:.3f}–{spread['max']:.3f}); given the clipped ascent's time "
        f"({len(equal_time['history'])} rollouts): {equal_time['best']['objective']:.3f}"
    )
    for name, run in runs.items():
        best = run["best"]
        print(
            f"  {name}: best {best['objective']:.3f} at {np.round(best['angles'], 1).tolist()} "
            f"({run['seconds']:.0f} s)"
        )

    plot(report)
    if args.video:
        candidates = [run["best"] for run in runs.values()] + [equal_time["best"]]
        best = max(candidates, key=lambda h: h["objective"])
        render(pour, best["angles"], RESULTS / "pour_design.mp4")
        render(pour, pour.start, RESULTS / "pour_design_start.mp4")
        print(f"wrote {RESULTS / 'pour_design.mp4'} and pour_design_start.mp4")


if __name__ == "__main__":
    main()
