# Two entry points: `make demo` (the main job on the built-in synthetic collection) and `make test` (lint, then
# every test; what CI runs). `make test-fast` skips the slow end-to-end tests, `make lint` only lints.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
DEMO := demo

.PHONY: demo test test-fast lint setup clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# A user's own torch is kept; otherwise take the CPU build (an open range would pull a multi-GB CUDA build).
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[test]"
	touch $@

setup: $(VENV)/.installed
	$(PY) -m deformable.rasterizer_compiled

demo: setup
	$(PY) scripts/make_synthetic.py $(DEMO)/collection --n 120 --test 20 --seed 0
	$(PY) scripts/fit_collection.py $(DEMO)/collection --out $(DEMO)/run

lint: setup
	$(PY) -m ruff check .

test: lint
	$(PY) -m pytest -q tests

test-fast: setup
	$(PY) -m pytest -q tests -m "not slow"

clean:
	rm -rf $(VENV) $(DEMO)
