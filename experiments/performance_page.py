"""Write docs/performance.md from the benchmarks' results files, so that every figure on it is
a results file's, with that file's command, date, commit, build and CPU.

    python experiments/performance_page.py [--check]

The benchmarks (run them one after the other on a quiet machine, then this):

    python experiments/bench_peers.py --spacings 0.05 --rounds 6 --peers taichi \\
        --out experiments/results/bench_peers_taichi_10k.json
    python experiments/bench_peers.py --spacings 0.0294117647 --steps 100 --rounds 4 \\
        --peers taichi --out experiments/results/bench_peers_taichi_48k.json
    python experiments/bench_run.py --particles 10000
    python experiments/bench_cli.py --rounds 3
    python experiments/grad_memory.py
    python experiments/grad_memory.py --particles 2000 --steps 10 40 160 --time --repeats 2 \\
        --out experiments/results/grad_time_2k.json
    python experiments/bench_step.py --profile --repeats 3
    python experiments/scaling.py --sizes 5000 10000 20000 50000 100000 --repeats 2

--check compares the page with what the results give and fails where they differ.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
PAGE = HERE.parent / "docs" / "performance.md"


def load(name: str) -> dict:
    return json.loads((RESULTS / name).read_text())


def provenance_of(report: dict) -> dict:
    return report.get("provenance") or report.get("meta", {}).get("provenance")


def source(name: str, report: dict) -> str:
    p = provenance_of(report)
    return (
        f"`{p['command']}`; {p['date']}, commit {p['commit']}, {p['build']} build, "
        f"{p['cpu']} ({p['cores']} cores), jax {p['jax']}; `experiments/results/{name}`."
    )


def table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _count(n: int) -> str:
    return f"{n:,}".replace(",", " ")


def _rounds(values, per_round):
    return [min(values[k : k + per_round]) for k in range(0, len(values), per_round)]


def peers_section() -> str:
    rows, sources = [], []
    for name in ("bench_peers_taichi_10k.json", "bench_peers_taichi_48k.json"):
        report = load(name)
        repeats = report["meta"]["repeats"]
        for row in report["rows"]:
            taichi, step, run = row["taichi"], row["jpbf"], row.get("jpbf_run")
            per_round = np.array(_rounds(step["ms_per_step_all"], repeats)) / np.array(
                _rounds(taichi["ms_per_step_all"], repeats)
            )
            rows.append(
                [
                    f"{step['particles']:,}".replace(",", " "),
                    f"{taichi['ms_per_step']:.1f} ms",
                    f"{step['ms_per_step']:.1f} ms",
                    f"{run['ms_per_step']:.1f} ms" if run else "",
                    f"**{row['ratio_jpbf_over_taichi']:.2f}**",
                    f"**{row['ratio_jpbf_run_over_taichi']:.2f}**" if run else "",
                    f"{per_round.min():.2f}–{per_round.max():.2f} ({np.median(per_round):.2f})",
                    f"{taichi['compile_s']:.1f} s / {step['compile_s']:.1f} s",
                ]
            )
        sources.append(source(name, report))
    return "\n".join(
        [
            "## The step against a Taichi PBF",
            "",
            "The benchmark dam break (tank 3 × 2 × 1 m, block 1 × 1.25 × 1 m in a corner,",
            "h = 2 × spacing, dt 0.005, 4 iterations, XSPH 0.01, s_corr on, float32, 50 settle",
            "steps, then windows of 20 steps at 10k, 8 at 48.5k). The Taichi PBF",
            "(`experiments/peers/taichi_pbf.py`, Taichi 1.7.4 on the CPU, 2 threads) is written",
            "as Taichi's own `pbf2d.py` example writes it, with jpbf's formulas, masses, ε and",
            "starting positions; it clamps onto the box and has no wall term, so it does less",
            "work per particle than jpbf's boundary walls. The programs alternate, round by",
            "round; each cell is the best window of all rounds, and the per-round column is",
            "jpbf's step over Taichi's in each round. `jpbf run` is `jpbf.run` end to end with",
            "a frame every 20 steps.",
            "",
            table(
                [
                    "particles",
                    "Taichi PBF",
                    "jpbf step",
                    "`jpbf run`",
                    "jpbf step / Taichi",
                    "`jpbf run` / Taichi",
                    "per round: range (median)",
                    "compile: Taichi / jpbf",
                ],
                rows,
            ),
            "",
            *[f"- {s}" for s in sources],
        ]
    )


def run_section() -> str:
    name = f"bench_run_{10000}.json"
    report = load(name)
    rows = [
        [
            r["save_every"],
            f"**{r['ratio_median']:.2f}×** ({', '.join(f'{x:.2f}' for x in r['ratios'])})",
            f"{min(r['run_ms_per_step']):.1f}",
            f"{min(r['compiled_ms_per_step']):.1f}",
            r["reallocations"],
        ]
        for r in report["rows"]
    ]
    return "\n".join(
        [
            "## `jpbf run` against its own compiled step",
            "",
            "The benchmark dam break from rest, "
            f"{_count(report['rows'][0]['particles'])} particles,",
            f"{report['steps']} steps: each repeat's `jpbf.run` (a run of the steps minus a run",
            "of 20, both compiled first) over the compiled chunk of the same steps on lists",
            "sized beforehand, timed just before and after it; the median of the repeats and",
            "each repeat's ratio. A frame costs its own neighbour search and density pass at",
            "the frame's positions, its copy to the host and its write.",
            "",
            table(
                [
                    "save_every",
                    "run / compiled step: median (each repeat)",
                    "run, ms/step (best)",
                    "compiled step, ms/step (best)",
                    "list growths",
                ],
                rows,
            ),
            "",
            f"- {source(name, report)}",
        ]
    )


def cli_section() -> str:
    name = "bench_cli.json"
    report = load(name)
    states = ("off", "cold", "warm")
    rows = [
        [
            f"`jpbf {job}`",
            *[f"{by[s]['best_s']:.1f} / {by[s]['median_s']:.1f} s" for s in states if s in by],
        ]
        for job, by in report["results"].items()
    ]
    return "\n".join(
        [
            "## The commands end to end",
            "",
            "What a user waits for: each command in a fresh process (`python -m jpbf.cli`,",
            "imports included). The run is `experiments/scenes/dam_break_small.toml` (2D, 200",
            "particles, 60 steps); the fit is `jpbf fit` of its XSPH c and vorticity ε from its",
            "front, starting 3× too low. Best / median of the rounds, with the compilation",
            "cache off, cold (an empty cache, filled by the run) and warm (filled).",
            "",
            table(["command", "cache off", "cold", "warm"], rows),
            "",
            f"- {source(name, report)}",
        ]
    )


def step_section() -> str:
    name = "bench_step.json"
    report = load(name)
    rows = []
    for r in report["rows"]:
        rows.append(
            [
                f"{r['particles']:,}".replace(",", " "),
                r["backend_neighbors"],
                r["backend_pairs"],
                f"{r['ms_per_step']:.1f}",
                f"{r['compile_s']:.1f}",
                r["neighbor_capacity"],
                f"{r['peak_rss_mib']:.0f}",
                f"{100 * r['density_error_mean']:.2f} % / {100 * r['density_error_max']:.1f} %",
                f"{r['ms_no_iterations']:.1f}" if "ms_no_iterations" in r else "",
                f"{r['ms_no_iterations_no_search']:.1f}"
                if "ms_no_iterations_no_search" in r
                else "",
            ]
        )
    return "\n".join(
        [
            "## Backends side by side",
            "",
            "The same benchmark dam break from t = 0.25 s, each combination of neighbour",
            "search and pair passes in its own process, the best of the repeats of the compiled",
            'chunk `jpbf run` uses. "no iter" drops the constraint iterations from the same',
            'chunk, "no iter, no search" also freezes the neighbour list: the differences',
            "split a step into iterations, search and the rest.",
            "",
            table(
                [
                    "particles",
                    "neighbours",
                    "pairs",
                    "ms/step",
                    "compile s",
                    "K",
                    "peak MiB",
                    "density error mean / max",
                    "no iter",
                    "no iter, no search",
                ],
                rows,
            ),
            "",
            f"- {source(name, report)}",
        ]
    )


def gradient_section() -> str:
    name, timed = "grad_memory.json", "grad_time_2k.json"
    memory, times = load(name), load(timed)
    modes = ("none", "step", "nested")
    rows = [[r["steps"], *[f"{r[m]:.0f} MiB" for m in modes if m in r]] for r in memory["rows"]]
    time_rows = [
        [
            r["steps"],
            f"{r['forward_s']:.2f} s",
            *[
                f"{r[m + '_s']:.2f} s ({r[m + '_s'] / r['forward_s']:.1f}×)"
                for m in modes
                if m + "_s" in r
            ],
        ]
        for r in times["rows"]
    ]
    return "\n".join(
        [
            "## Gradients",
            "",
            "Memory of the compiled gradient of a rollout loss with respect to the parameters",
            "(XLA's accounting of the compiled program, not a measured peak), 3D dam break",
            f"({_count(memory['rows'][0]['particles'])} particles), float32, without "
            "checkpointing,",
            "with a checkpoint per step (the default) and nested (√steps chunks):",
            "",
            table(["steps", "no checkpointing", "per step", "nested"], rows),
            "",
            f"- {source(name, memory)}",
            "",
            f"Time, {_count(times['rows'][0]['particles'])} particles, best of the repeats; in",
            "brackets over the forward rollout:",
            "",
            table(["steps", "forward", "no checkpointing", "per step", "nested"], time_rows),
            "",
            f"- {source(timed, times)}",
        ]
    )


def scaling_section() -> str:
    name = "scaling.json"
    report = load(name)
    rows = [
        [f"{r['particles']:,}".replace(",", " "), f"{r['ms_per_step']:.1f}",
         f"{1000 * r['ms_per_step'] / r['particles']:.2f}"]
        for r in report["rows"]
    ]  # fmt: skip
    return "\n".join(
        [
            "## Against particle count",
            "",
            "The 3D dam break (default scene) at growing particle counts, the default",
            "backends, the best of the repeats after 20 settle steps; the log-log slope of",
            f"ms per step against particles is {report['meta']['slope']:.2f} (1 is linear).",
            "",
            table(["particles", "ms/step", "µs per particle"], rows),
            "",
            f"- {source(name, report)}",
        ]
    )


HEAD = """# Performance

Current numbers, each table from one results file written by one command, with the date,
commit, compiled build (`baseline` for every x86-64 CPU, `avx2` where the CPU has it) and
CPU it ran on. The machine is a shared 2-core x86-64 virtual machine whose speed moves by
20–40 % between runs: compare the ratios taken side by side within one table, not absolute
times across tables. This page is written by `python experiments/performance_page.py` from
those files (its docstring lists the commands); how the speed came about is on
[How the speed came about](performance_history.md).
"""

OPEN = """## Not met yet

- `jpbf run` within 10 % of its compiled step at every save_every: a frame's checks search
  again at the frame's positions (the step's lists are of the predicted ones), which costs
  about as much as the step's own search, so at save_every 1 and 5 a run stays above it.
- A gradient within 3× its forward rollout: a step-checkpointed gradient runs each step
  forward twice (the sweep that keeps each step's input, and again on the way back, where
  the passes also write what their VJP reads) and then the VJP, which takes about twice
  the passes' forward time.
- A GPU measurement: `experiments/gpu_bench.sh` (10k to 1M particles, the `grid` search and
  pure-JAX passes, which run on GPU) runs on the CPU in the tests but has not run on a GPU.
"""


def page() -> str:
    sections = [
        HEAD,
        peers_section(),
        run_section(),
        cli_section(),
        step_section(),
        gradient_section(),
        scaling_section(),
        OPEN,
    ]
    return "\n\n".join(s.strip("\n") for s in sections) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args()
    text = page()
    if args.check:
        if PAGE.read_text() != text:
            sys.exit(
                "docs/performance.md differs from its results: run experiments/performance_page.py"
            )
        return
    PAGE.write_text(text)
    print(f"wrote {PAGE}")


if __name__ == "__main__":
    main()
