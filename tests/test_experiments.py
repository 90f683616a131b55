"""The benchmark scripts the performance figures come from still run, on tiny problems: a
script that no test runs breaks unnoticed when the library under it changes (each of these
did once). What they measure is not checked here, only that they measure it."""

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from jpbf import native

EXPERIMENTS = Path(__file__).parent.parent / "experiments"
pytestmark = pytest.mark.skipif(not native.available(), reason=str(native.unavailable_reason()))


def _run(script, *args):
    done = subprocess.run(
        [sys.executable, str(EXPERIMENTS / script), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=EXPERIMENTS,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_bench_step_profiles_the_default_backends(tmp_path):
    out = tmp_path / "step.json"
    _run(
        "bench_step.py", "--spacings", 0.1, "--backends", "native:native", "--steps", 4,
        "--repeats", 1, "--settle", 4, "--profile", "--out", out,
    )  # fmt: skip
    (row,) = json.loads(out.read_text())["rows"]
    assert row["ms_per_step"] > 0 and row["ms_no_iterations"] > 0
    assert 0 <= row["density_error_mean"] <= row["density_error_max"] < 1


@pytest.mark.parametrize("target", ["passes", "vjp", "search", "xsph", "xsph-vjp", "frame"])
def test_the_avx2_build_equals_the_build_for_every_cpu_to_the_bit(target):
    """compare_builds.py on the two builds jpbf ships (the library with itself where there is
    no AVX2 build): every kernel's output equal to the bit, as the AVX2 build contracts no
    sums into FMAs."""
    baseline, avx2 = native.library_path("baseline"), native.library_path("avx2")
    other = avx2 if avx2 is not None and native._cpu_has_avx2(baseline) else baseline
    printed = _run("compare_builds.py", 0.1, baseline, other, "--target", target, "--repeats", 1)
    assert f"{target}; largest difference between the variants' outputs: 0\n" in printed
    assert printed.count(" ms, median ") == 2


def test_bench_run_sets_runs_against_the_compiled_step(tmp_path):
    out = tmp_path / "run.json"
    _run(
        "bench_run.py", "--particles", 1000, "--save-every", 5, "--steps", 10, "--repeats", 1,
        "--out", out,
    )  # fmt: skip
    (row,) = json.loads(out.read_text())["rows"]
    # A run 10 steps longer than another can even read faster on a busy machine: the ratio's
    # value is noise at this size, only its presence is checked.
    assert math.isfinite(row["ratios"][0]) and row["compiled_ms_per_step"][0] > 0
    assert math.isfinite(row["headroom_ratios"][0]) and row["headroom_ratios"][0] > 0
    assert row["reallocations"] >= 0


def test_grad_memory_times_a_checkpointed_gradient(tmp_path):
    out = tmp_path / "grad.json"
    _run(
        "grad_memory.py", "--particles", 300, "--steps", 3, "--modes", "step", "--time",
        "--repeats", 1, "--out", out,
    )  # fmt: skip
    report = json.loads(out.read_text())
    (row,) = report["rows"]
    assert row["step"] > 0 and row["step_s"] > 0 and row["forward_s"] > 0
    assert set(report["provenance"]) >= {"date", "commit", "build", "cpu", "command"}


def test_the_gpu_benchmark_runs_here_on_the_cpu(tmp_path):
    """`gpu_bench.sh` has had no GPU to run on: it must at least run end to end (on the CPU,
    tiny sizes) and write a row per size with the device and its timing."""
    out = tmp_path / "gpu"
    done = subprocess.run(
        ["bash", str(EXPERIMENTS / "gpu_bench.sh")],
        capture_output=True,
        text=True,
        timeout=600,
        env={
            **os.environ,
            "PYTHON": sys.executable,
            "JAX_PLATFORMS": "cpu",  # the CPU path even where a GPU is visible
            "SIZES": "500 1000",
            "STEPS_BUDGET": "4000",
            "OUT": str(out),
        },
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "no GPU visible to JAX; timing the CPU" in done.stdout
    rows = json.loads(out.with_suffix(".json").read_text())["rows"]
    assert [r["requested"] for r in rows] == [500, 1000]
    assert all(r["device"] == "cpu" and r["ms_per_step"] > 0 for r in rows)
    assert out.with_suffix(".png").stat().st_size > 0


def test_the_performance_page_is_its_results_files():
    """docs/performance.md is written from the benchmarks' results files: it must say what
    they hold, and each of them must carry its provenance (date, commit, build, CPU)."""
    done = subprocess.run(
        [sys.executable, str(EXPERIMENTS / "performance_page.py"), "--check"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    page = (EXPERIMENTS.parent / "docs" / "performance.md").read_text()
    cited = sorted(set(re.findall(r"experiments/results/([\w.]+\.json)", page)))
    assert len(cited) >= 7
    for name in cited:
        report = json.loads((EXPERIMENTS / "results" / name).read_text())
        record = report.get("provenance") or report["meta"]["provenance"]
        assert {"date", "commit", "build", "cpu", "command"} <= set(record), name


def _provenance_of(report) -> dict:
    """A results file's record of the run that wrote it (the last run's, where it keeps a list)."""
    if isinstance(report, dict):
        for holder in (report, report.get("meta"), report.get("machine")):
            if isinstance(holder, dict) and isinstance(holder.get("provenance"), dict):
                return holder["provenance"]
        runs = report.get("runs")
        if isinstance(runs, list) and runs and isinstance(runs[-1], dict):
            return runs[-1].get("provenance") or {}
    return {}


def test_every_results_file_the_docs_cite_says_when_where_and_from_which_code():
    """A figure on a docs page comes from a results file; the file must say its date, the
    command, the commit, the build and the CPU. Cited as `results/NAME.json` (or `.png`,
    `.{json,png}`, `.*`), or by its script, `python experiments/NAME.py`, where that script
    writes results/NAME.json or results/NAME_*.json."""
    docs = EXPERIMENTS.parent / "docs"
    results = EXPERIMENTS / "results"
    cited = {}
    for page in sorted(docs.glob("*.md")):
        text = page.read_text()
        stems = set(re.findall(r"results/(\w+)\.(?:json|png|md|mp4|\{|\*)", text))
        stems |= set(re.findall(r"python experiments/(\w+)\.py", text))
        for stem in stems:  # NAME.json, or the NAME_*.json a script writes by its options
            for path in results.glob(f"{stem}*.json"):
                if path.stem == stem or path.stem.startswith(f"{stem}_"):
                    cited.setdefault(path.name, []).append(page.name)
    assert len(cited) >= 20
    missing = {}
    for name, pages in sorted(cited.items()):
        record = _provenance_of(json.loads((results / name).read_text()))
        lacking = {"date", "commit", "build", "cpu", "command"} - set(record)
        if lacking:
            missing[name] = (sorted(lacking), pages)
    assert not missing, missing
