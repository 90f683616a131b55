# `make demo` and `make test` work on a fresh clone: they build .venv first if needed.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install demo test test-slow bench bench-peers scaling docs clean lint

# setup.py builds the compiled kernels: a changed source reinstalls.
$(STAMP): pyproject.toml setup.py $(wildcard jpbf/native/*.cc jpbf/native/*.h)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/jpbf run dam_break --out out/dam_break.h5 --force
	$(VENV)/bin/jpbf render out/dam_break.h5 --png out/dam_break.png --force
	$(VENV)/bin/jpbf info out/dam_break.h5

# One worker per core (the notebooks, run together by one fixture, stay on one worker).
# The tests' programs are small, so compiling them is most of the suite's time: LLVM's cheap
# passes cut it by a quarter (results are checked to tolerances, never to the bit across
# builds). Runs outside the tests keep XLA's defaults.
TEST_XLA_FLAGS ?= --xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true
test: $(STAMP)
	XLA_FLAGS="$(TEST_XLA_FLAGS)" $(PY) -m pytest -q -n auto --dist loadgroup

test-slow: $(STAMP)
	XLA_FLAGS="$(TEST_XLA_FLAGS)" $(PY) -m pytest -q -n auto --dist loadgroup -m slow

lint: $(STAMP)
	$(PY) -m ruff check . && $(PY) -m ruff format --check .

docs: $(STAMP)
	$(VENV)/bin/mkdocs build --strict --site-dir out/site

bench: $(STAMP)
	$(PY) experiments/bench_step.py

scaling: $(STAMP)
	$(PY) experiments/scaling.py

# Peers live in their own venv, never in jpbf's dependencies.
PEERS_VENV ?= .venv-peers
$(PEERS_VENV)/.installed-taichi:
	$(PYTHON) -m venv $(PEERS_VENV)
	$(PEERS_VENV)/bin/python -m pip install --quiet "pysplishsplash==2.19" "taichi==1.7.4" numpy
	touch $@

bench-peers: $(STAMP) $(PEERS_VENV)/.installed-taichi
	$(PY) experiments/bench_peers.py --rounds 3 --peer-python $(PEERS_VENV)/bin/python

clean:
	rm -rf out .pytest_cache
