#!/usr/bin/env bash
# Milliseconds per step on a GPU from 10k to 1M particles (the benchmark 3D dam break of
# bench_step.py, float32, 4 iterations, dt 0.005, XSPH 0.01, the default backends: on GPU the
# `grid` search and the pure-JAX pair passes, since the compiled `native` ones are CPU only).
# Installs nothing: uses the venv's python (override with PYTHON=...), which must have jax
# with CUDA (`pip install -e ".[cuda]"`). Kept short (not yet timed on a GPU): few settle
# steps, one compilation per size, about 2M particle-steps per timing (STEPS_BUDGET). Writes
# experiments/results/gpu_scaling.{json,png} (OUT=... elsewhere).
#
#     experiments/gpu_bench.sh                 # SIZES="10000 50000 200000 1000000" by default
#     SIZES="10000 100000" experiments/gpu_bench.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
SIZES=${SIZES:-"10000 50000 200000 1000000"}
OUT=${OUT:-experiments/results/gpu_scaling}
"$PY" - <<'PY'
import jax
device = jax.devices()[0]
print(f"jax {jax.__version__}, {jax.default_backend()}: {getattr(device, 'device_kind', device)}")
if jax.default_backend() == "cpu":
    print("warning: no GPU visible to JAX; timing the CPU")
PY
# shellcheck disable=SC2086
exec timeout "${TIMEOUT:-290}" "$PY" experiments/scaling.py --sizes $SIZES --settle 10 --repeats 3 \
    --steps-budget "${STEPS_BUDGET:-2000000}" --out "$OUT"
