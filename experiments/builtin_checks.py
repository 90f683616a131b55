"""The frame checks of built-in scenes run as `jpbf run` runs them: per scene, the bulk
fluid's mean expansion, number density and compression at every frame, their extremes over
the run and their values at the last frame (which `jpbf run`'s warnings read).

    python experiments/builtin_checks.py [dam_break_2d dam_obstacle ...]
    python experiments/builtin_checks.py dam_break dam_break:physics.scorr_k=0 \
        dam_break:solver.constraint=bilateral

A scene may carry overrides after a colon, comma-separated KEY=VALUE as `jpbf run --set`
takes them.

Writes results/builtin_checks.json (a run's results at the top, the runs before it under
`earlier_runs`).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from provenance import provenance

import jpbf

RESULTS = Path(__file__).parent / "results"
SERIES = ("expansion_mean", "number_density", "density_error_mean", "density_error_max")


def parsed(spec: str) -> tuple[str, dict]:
    """'scene:key=value,key=value' as (scene, overrides); values as JSON where they parse."""
    name, _, rest = spec.partition(":")
    overrides = {}
    for item in filter(None, rest.split(",")):
        key, _, text = item.partition("=")
        try:
            overrides[key] = json.loads(text)
        except json.JSONDecodeError:
            overrides[key] = text
    return name, overrides


def checks_of(spec: str, folder: Path) -> dict:
    name, overrides = parsed(spec)
    path = folder / f"run{len(list(folder.iterdir()))}.h5"
    start = time.perf_counter()
    jpbf.run(jpbf.load(name, overrides), path, force=True, progress=False)
    seconds = time.perf_counter() - start
    data = jpbf.read(path)
    time_of = np.asarray(data["time"], float)
    row = dict(scene=name, overrides=overrides, frames=int(time_of.size), seconds=round(seconds, 1))
    for key in SERIES:
        values = np.asarray(data[key], float)
        pick = np.nanargmin if key == "number_density" else np.nanargmax
        worst = int(pick(values))
        row[key] = dict(
            last=float(values[-1]),
            extreme=float(values[worst]),
            extreme_at_s=float(time_of[worst]),
            every_frame=[round(float(v), 6) for v in values],
        )
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="*", default=["dam_break_2d", "dam_obstacle"])
    args = parser.parse_args(argv)
    out = RESULTS / "builtin_checks.json"
    before = json.loads(out.read_text()) if out.is_file() else {}
    runs = before.get("earlier_runs", [])
    if before.get("scenes"):
        runs = [dict(provenance=before["provenance"], scenes=before["scenes"]), *runs]
    report = dict(provenance=provenance(), scenes=[])
    with tempfile.TemporaryDirectory() as folder:
        for name in args.scenes:
            row = checks_of(name, Path(folder))
            report["scenes"].append(row)
            e = row["expansion_mean"]
            print(
                f"{name}: expansion at most {e['extreme']:.2%} (t = {e['extreme_at_s']:.2f} s), "
                f"last frame {e['last']:.2%}; number density last "
                f"{row['number_density']['last']:.3f} [{row['seconds']} s]",
                flush=True,
            )
    report["earlier_runs"] = runs  # the runs before this one, the latest first
    out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
