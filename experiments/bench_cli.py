"""`jpbf run` and `jpbf fit` end to end through the command, as a user waits for them.

    python experiments/bench_cli.py [--rounds 3] [--jobs run fit] [--against CHECKOUT]
                                    [--fit-keys physics.viscosity,physics.vorticity] [--out FILE]

Each command runs in its own process (`python -m jpbf.cli`, imports included), in three
states of the compilation cache: off (`JPBF_CACHE_DIR=off`, every program compiled), cold
(an empty cache, filled by this run) and warm (the cache the cold run filled). The rounds
alternate the states so that they see the same machine load; the best and median of each are
reported. The run is `experiments/scenes/dam_break_small.toml` (2D, 200 particles, 60 steps);
the fit is the default `jpbf fit` of its XSPH c and vorticity ε from its front, starting 3×
too low (as `fit_observations.py` fits it). --against times another checkout of jpbf (its
folder, put first on PYTHONPATH; compiled library built there) beside this one, cache off,
in the same rounds. Writes results/bench_cli.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from provenance import provenance

HERE = Path(__file__).parent
SCENE = HERE / "scenes" / "dam_break_small.toml"
HIDDEN = {"physics.viscosity": 0.05, "physics.vorticity": 0.05}  # the scene's own values


def command(*args, cache: str, checkout: str | None = None) -> float:
    """Seconds for one `jpbf ARGS` in a fresh process with JPBF_CACHE_DIR=cache, of the
    jpbf in `checkout` (default: the one this Python imports)."""
    env = {**os.environ, "JPBF_CACHE_DIR": cache}
    if checkout:
        env["PYTHONPATH"] = os.pathsep.join([checkout, env.get("PYTHONPATH", "")])
    start = time.perf_counter()
    done = subprocess.run(  # in a neutral folder: `-m` puts the working folder first on the path
        [sys.executable, "-m", "jpbf.cli", *map(str, args)],
        env=env,
        capture_output=True,
        text=True,
        cwd=tempfile.gettempdir(),
    )
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"jpbf {' '.join(map(str, args))} failed: {done.stderr[-2000:]}")
    return seconds


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--jobs", nargs="+", choices=("run", "fit"), default=["run", "fit"])
    parser.add_argument("--against", help="another checkout of jpbf, timed beside this one")
    parser.add_argument("--fit-keys", default="physics.viscosity,physics.vorticity")
    parser.add_argument("--out", default=str(HERE / "results" / "bench_cli.json"))
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp())
    target = tmp / "target.h5"
    command("run", SCENE, "--out", target, "--quiet", cache="off")
    front = tmp / "front.csv"
    command("observe", target, "--as", "front", "--out", front, cache="off")
    keys = args.fit_keys.split(",")
    start = [f"--set={k}={HIDDEN[k] / 3}" for k in keys]
    every = {  # the commands; each overwrites its own output
        "run": ["run", SCENE, "--out", tmp / "run.h5", "--quiet"],
        "fit": [
            "fit",
            front,
            "--scene",
            SCENE,
            "--params",
            ",".join(keys),
            *start,
            "--out",
            tmp / "fit.json",
        ],
    }
    runs = {
        job: lambda cache, checkout=None, argv=argv: command(
            *argv, "--force", cache=cache, checkout=checkout
        )
        for job, argv in every.items()
    }
    jobs = {job: runs[job] for job in args.jobs}
    states = (["against, off"] if args.against else []) + ["off", "cold", "warm"]
    times = {job: {state: [] for state in states} for job in jobs}
    for k in range(args.rounds):
        for job, run in jobs.items():
            cache = str(tmp / f"cache_{job}_{k}")
            if args.against:
                times[job]["against, off"].append(run("off", args.against))
            times[job]["off"].append(run("off"))
            times[job]["cold"].append(run(cache))
            times[job]["warm"].append(run(cache))
            print(job, k, {s: round(t[-1], 2) for s, t in times[job].items()}, flush=True)
    summary = {
        job: {
            s: {"best_s": min(t), "median_s": float(np.median(t)), "all_s": t}
            for s, t in by.items()
        }
        for job, by in times.items()
    }
    for job, by in summary.items():
        line = ", ".join(f"{s} {v['best_s']:.1f} / {v['median_s']:.1f} s" for s, v in by.items())
        print(f"jpbf {job} (best / median): {line}")
    record = {
        "provenance": provenance(),
        "date": time.strftime("%Y-%m-%d"),
        "command": " ".join(sys.argv),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "scene": SCENE.name,
        "fit_keys": keys,
        "against": args.against,
        "results": summary,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
