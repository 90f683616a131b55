# `make demo` and `make test` work on a fresh clone: they build .venv first if needed.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install demo test test-slow bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/jpbf run dam_break --out out/dam_break.h5 --force
	$(VENV)/bin/jpbf render out/dam_break.h5 --png out/dam_break.png --force
	$(VENV)/bin/jpbf info out/dam_break.h5

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

bench: $(STAMP)
	$(PY) experiments/bench_step.py

clean:
	rm -rf out .pytest_cache
