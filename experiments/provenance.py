"""What a results file records about the run that wrote it: when, on what, from which code.

    from provenance import provenance
    report["provenance"] = provenance()

`tests/test_experiments.py` checks that the results the performance page cites carry it.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
KEYS = ("date", "command", "commit", "build", "cpu", "cores", "jax", "python")


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else the platform's processor string."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def commit() -> str:
    """The checkout's commit, with "+changes" where the work tree differs from it."""

    def git(*args):
        done = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True)
        return done.stdout.strip() if done.returncode == 0 else ""

    head = git("rev-parse", "--short=12", "HEAD") or "unknown"
    # Results written by this or an earlier run of the batch are not code changes.
    changed = git(
        "status", "--porcelain", "--untracked-files=no", "--", "jpbf", "experiments",
        ":!experiments/results",
    )  # fmt: skip
    return head + ("+changes" if changed else "")


def provenance(command: str | None = None) -> dict:
    """The record: ISO date and time (UTC), the command, commit, jpbf's compiled build
    ("baseline", "avx2", or why none loads), CPU model and cores, jax and Python versions."""
    import jax

    from jpbf import native

    script = Path(sys.argv[0])
    shown = f"experiments/{script.name}" if script.parent.name == "experiments" else str(script)
    return {
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": command or " ".join(["python", shown, *sys.argv[1:]]),
        "commit": commit(),
        "build": native.build() or f"none ({native.unavailable_reason()})",
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "jax": jax.__version__,
        "python": platform.python_version(),
    }


def caption(record: dict) -> str:
    """One line for a figure or a table: command, date, commit, build, CPU."""
    return (
        f"`{record['command']}`, {record['date']}, commit {record['commit']}, "
        f"{record['build']} build, {record['cpu']} ({record['cores']} cores), jax {record['jax']}"
    )
